"""Acting-time copies with BatchNorm folded: same outputs, refreshed after training, invisible to checkpoints."""

import torch
from torch import nn

from viola_rl.fusion import InferenceCopy, fold_batchnorm
from viola_rl.modules.trunks import ResNet18Trunk
from viola_rl.proposals.rpn import SimRPN


def _with_running_stats(net: nn.Module, shape=(4, 3, 64, 64)) -> nn.Module:
    """Train-mode passes so every BatchNorm has non-trivial running statistics."""
    net.train()
    with torch.no_grad():
        for _ in range(3):
            net(torch.rand(shape) * 2)
    return net.eval()


def test_folded_resnet_trunk_computes_the_same_features_without_batchnorm():
    torch.manual_seed(0)
    trunk = _with_running_stats(ResNet18Trunk("layer2"))
    folded = fold_batchnorm(trunk)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules())
    assert any(isinstance(m, nn.BatchNorm2d) for m in trunk.modules())  # the original is untouched
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        ref, out = trunk(x), folded(x.contiguous(memory_format=torch.channels_last))
    assert torch.allclose(ref, out, atol=1e-4, rtol=1e-4)


def test_inference_copy_follows_weight_changes_and_stays_out_of_the_state_dict():
    torch.manual_seed(0)
    net = _with_running_stats(nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.ReLU()), (4, 3, 8, 8))
    cache = InferenceCopy()
    x = torch.rand(1, 3, 8, 8)
    first = cache(net)
    assert cache(net) is first  # unchanged weights: no rebuild
    with torch.no_grad():
        net[0].weight.mul_(2.0)  # what an optimiser step does: in place
    second = cache(net)
    assert second is not first
    with torch.no_grad():
        assert torch.allclose(second(x), net(x), atol=1e-5)
    net.load_state_dict(
        {k: v + 1 for k, v in net.state_dict().items() if v.is_floating_point()}, strict=False
    )
    with torch.no_grad():
        assert torch.allclose(cache(net)(x), net(x), atol=1e-5)


def test_rpn_proposes_the_same_boxes_through_its_acting_copy():
    torch.manual_seed(0)
    rpn = SimRPN(width=8, channels=16, fine_anchor_sizes=(5, 8))
    rpn.train()
    with torch.no_grad():  # non-trivial BatchNorm statistics
        for _ in range(3):
            rpn.backbone.forward_levels(torch.rand(4, 3, 128, 128))
    rpn.eval()
    images = (torch.rand(2, 3, 128, 128) * 255).to(torch.uint8)
    boxes_fast, scores_fast = rpn.raw_proposals(images)
    assert "_inference" in rpn.__dict__  # the acting copy was used
    keys = set(rpn.state_dict())
    assert not any("_inference" in k for k in keys)

    class Reference(SimRPN):  # the same weights through the trained modules
        def _nets(self):
            return self.backbone, self.fine, self.rpn.head

    ref = Reference(width=8, channels=16, fine_anchor_sizes=(5, 8))
    ref.load_state_dict(rpn.state_dict())
    ref.eval()
    boxes_ref, scores_ref = ref.raw_proposals(images)
    for a, b, sa, sb in zip(boxes_fast, boxes_ref, scores_fast, scores_ref):
        assert a.shape == b.shape
        assert torch.allclose(a, b, atol=1e-3)
        assert torch.allclose(sa, sb, atol=1e-5)


def _conv_kernels(module: nn.Module, x: torch.Tensor) -> set[str]:
    from torch.profiler import ProfilerActivity, profile

    with torch.no_grad(), profile(activities=[ProfilerActivity.CPU]) as prof:
        module(x)
    return {e.key for e in prof.key_averages()} & {"aten::mkldnn_convolution", "aten::_slow_conv2d_forward"}


def test_acting_copy_runs_batch_one_convolutions_on_onednn_with_the_same_features():
    """Acting on one frame, ResNet-18's layer1 / layer2 convolutions are small batch-1 fp32 inputs, which
    PyTorch's dispatch sends to its slower native kernel; the acting copy's convolutions take oneDNN's."""
    if not torch.backends.mkldnn.is_available():
        import pytest

        pytest.skip("this torch build has no oneDNN")
    torch.manual_seed(0)
    trunk = _with_running_stats(ResNet18Trunk("layer2"))
    x = torch.rand(1, 3, 64, 64).contiguous(memory_format=torch.channels_last)
    plain = fold_batchnorm(trunk, onednn=False)
    fast = fold_batchnorm(trunk)
    assert all(type(m) is not nn.Conv2d for m in fast.modules())
    assert "aten::_slow_conv2d_forward" in _conv_kernels(plain, x)  # the dispatch this works around
    assert _conv_kernels(fast, x) == {"aten::mkldnn_convolution"}
    with torch.no_grad():
        assert torch.allclose(fast(x), trunk(x), atol=1e-4, rtol=1e-4)
        assert torch.allclose(fast(x), plain(x), atol=1e-4, rtol=1e-4)
    assert fast.state_dict().keys() == plain.state_dict().keys()


def test_onednn_conv_keeps_torch_path_where_it_does_not_apply():
    conv = nn.Conv2d(4, 4, 3, padding="same", padding_mode="zeros")
    fast = fold_batchnorm(nn.Sequential(conv))[0]
    x = torch.rand(1, 4, 8, 8, dtype=torch.float64)
    with torch.no_grad():
        assert torch.allclose(fast.double()(x), conv.double()(x))  # float64 and a "same" padding: torch's own
