"""A small class-agnostic region proposal network for 128 px simulation frames.

torchvision's ``RegionProposalNetwork`` + ``AnchorGenerator`` over a 7-conv backbone with one feature level at
stride 8 (16 x 16 for a 128 px frame, native resolution, no upscaling) and anchors sized for table-top objects in
128 px images. With ``fine_anchor_sizes`` set, a second, stride-4 level (32 x 32) is added for the smallest
objects: the stride-4 trunk features plus the upsampled stride-8 features (a one-step FPN), with its own light
head and the small anchors, while the stride-8 level keeps ``anchor_sizes``. Trained in simulation by :mod:`viola_rl.proposals.pretrain`; the shipped weights live in
``viola_rl/proposals/weights/``.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.rpn import RegionProposalNetwork, RPNHead, concat_box_prediction_layers

from viola_rl.fusion import InferenceCopy
from viola_rl.modules.saved import load_weights_only
from viola_rl.proposals.base import NMS_IOU, ProposalModel, ProposalModule, ResizedProposals

logger = logging.getLogger(__name__)

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "sim_rpn.pt"
DEFAULT_CARD = WEIGHTS_DIR / "sim_rpn.json"
#: the frame size the shipped RPN was pretrained at (its card may say otherwise for other weights)
RPN_IMAGE_SIZE = 128
ANCHOR_SIZES = (8, 14, 22, 34, 52, 80)
ASPECT_RATIOS = (0.5, 1.0, 2.0)
#: the two-level configuration the pretraining uses by default: small anchors on stride 4, the rest on stride 8
FINE_ANCHOR_SIZES = (5, 8, 11, 16)
COARSE_ANCHOR_SIZES = ANCHOR_SIZES


def _conv(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class SmallBackbone(nn.Module):
    """Stride-8 conv trunk (receptive field about 90 px): (N, 3, H, W) float in [0, 1] -> (N, C, H/8, W/8)."""

    def __init__(self, width: int = 32, out_channels: int = 128):
        super().__init__()
        self.out_channels = out_channels
        self.body = nn.Sequential(
            _conv(3, width, 2),
            _conv(width, 2 * width, 2),
            _conv(2 * width, 2 * width),
            _conv(2 * width, out_channels, 2),
            _conv(out_channels, out_channels),
            _conv(out_channels, out_channels, dilation=2),
            _conv(out_channels, out_channels, dilation=2),
        )
        self.register_buffer("mean", torch.tensor([0.5, 0.5, 0.5]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.25, 0.25, 0.25]).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body((x - self.mean) / self.std)

    def forward_levels(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(stride-4 features (N, 2 * width, H/4, W/4), stride-8 features (N, C, H/8, W/8))."""
        c4 = self.body[:3]((x - self.mean) / self.std)
        return c4, self.body[3:](c4)


class FineLevel(nn.Module):
    """Stride-4 feature map: 1x1 lateral of the stride-4 trunk + nearest-upsampled 1x1 of the stride-8 map."""

    def __init__(self, fine_in: int, coarse_in: int, out_channels: int):
        super().__init__()
        self.lateral = nn.Conv2d(fine_in, out_channels, 1)
        self.top_down = nn.Conv2d(coarse_in, out_channels, 1)

    def forward(self, c4: torch.Tensor, c8: torch.Tensor) -> torch.Tensor:
        up = nn.functional.interpolate(self.top_down(c8), size=c4.shape[-2:], mode="nearest")
        return self.lateral(c4) + up


class LevelHeads(nn.ModuleList):
    """One ``RPNHead`` per feature level (torchvision's ``RPNHead`` shares one head, which needs equal channel
    and anchor counts on all levels; the stride-4 level here is narrower, to keep the frame cost low)."""

    def forward(self, features: list[torch.Tensor]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        logits, deltas = [], []
        for head, f in zip(self, features):
            lg, dl = head([f])
            logits.append(lg[0])
            deltas.append(dl[0])
        return logits, deltas


class SimRPN(ProposalModel):
    """Class-agnostic RPN: images (N, 3, H, W) uint8 -> per-image boxes (XYXY pixels) and objectness scores."""

    def __init__(
        self,
        width: int = 32,
        channels: int = 128,
        anchor_sizes: tuple[int, ...] = ANCHOR_SIZES,
        aspect_ratios: tuple[float, ...] = ASPECT_RATIOS,
        pre_nms_top_n: int = 300,
        post_nms_top_n: int = 100,
        nms_thresh: float = 0.7,
        fine_anchor_sizes: tuple[int, ...] = (),
    ):
        """``fine_anchor_sizes`` empty: one stride-8 level (the first shipped weights); else two levels."""
        super().__init__()
        self.config = dict(
            width=width,
            channels=channels,
            anchor_sizes=list(anchor_sizes),
            aspect_ratios=list(aspect_ratios),
            pre_nms_top_n=pre_nms_top_n,
            post_nms_top_n=post_nms_top_n,
            nms_thresh=nms_thresh,
        )
        self.backbone = SmallBackbone(width, channels)
        ratios = tuple(aspect_ratios)
        if fine_anchor_sizes:
            self.config["fine_anchor_sizes"] = list(fine_anchor_sizes)
            self.fine = FineLevel(2 * width, channels, 2 * width)
            anchors = AnchorGenerator(
                sizes=(tuple(fine_anchor_sizes), tuple(anchor_sizes)), aspect_ratios=(ratios,) * 2
            )
            n_fine, n_coarse = anchors.num_anchors_per_location()
            head: nn.Module = LevelHeads([RPNHead(2 * width, n_fine), RPNHead(channels, n_coarse)])
        else:
            self.fine = None
            anchors = AnchorGenerator(sizes=(tuple(anchor_sizes),), aspect_ratios=(ratios,))
            head = RPNHead(channels, anchors.num_anchors_per_location()[0])
        self.rpn = RegionProposalNetwork(
            anchors,
            head,
            fg_iou_thresh=0.6,
            bg_iou_thresh=0.3,
            batch_size_per_image=256,
            positive_fraction=0.5,
            pre_nms_top_n=dict(training=2 * pre_nms_top_n, testing=pre_nms_top_n),
            post_nms_top_n=dict(training=2 * post_nms_top_n, testing=post_nms_top_n),
            nms_thresh=nms_thresh,
        )

    @property
    def max_k(self) -> int:
        """The RPN's ``post_nms_top_n``: the most boxes it keeps per frame."""
        return int(self.config["post_nms_top_n"])

    def _nets(self) -> tuple[SmallBackbone, FineLevel | None, nn.Module]:
        """(backbone, fine level, head): the trained modules, or when proposing (eval mode, no gradients) their
        :class:`~viola_rl.fusion.InferenceCopy` (BatchNorm folded, channels-last; same boxes)."""
        if self.training or torch.is_grad_enabled():
            return self.backbone, self.fine, self.rpn.head
        parts = nn.ModuleDict({"backbone": self.backbone, "head": self.rpn.head})
        if self.fine is not None:
            parts["fine"] = self.fine
        fast = self.__dict__.setdefault("_inference", InferenceCopy())(parts)
        return fast["backbone"], fast["fine"] if self.fine is not None else None, fast["head"]

    def _features(self, images: torch.Tensor) -> tuple[ImageList, dict[str, torch.Tensor], nn.Module]:
        """(image list, feature maps by level, the head to run on them)."""
        x = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
        sizes = [tuple(x.shape[-2:])] * x.shape[0]
        backbone, fine, head = self._nets()
        if backbone is not self.backbone:
            x_in = x.contiguous(memory_format=torch.channels_last)
        else:
            x_in = x
        if fine is None:
            return ImageList(x, sizes), {"0": backbone(x_in)}, head
        c4, c8 = backbone.forward_levels(x_in)
        return ImageList(x, sizes), {"0": fine(c4, c8), "1": c8}, head

    def losses(self, images: torch.Tensor, targets: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        """Training losses (objectness + box regression) for uint8 images and per-image ``{"boxes": (n, 4)}``."""
        image_list, feats, _ = self._features(images)
        _, losses = self.rpn(image_list, feats, targets)
        return losses

    def _anchors(self, image_list: ImageList, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        """The anchors of every image, computed once per (frame size, feature sizes, dtype, device) and reused:
        ``AnchorGenerator`` rebuilds the same grids on every call, a sizeable part of a batch-1 frame."""
        key = (
            tuple(image_list.tensors.shape[-2:]),
            tuple(tuple(f.shape[-2:]) for f in feats),
            feats[0].dtype,
            feats[0].device,
        )
        cache = self.__dict__.setdefault("_anchor_cache", {})
        if key not in cache:
            one = ImageList(image_list.tensors[:1], image_list.image_sizes[:1])
            cache.clear()
            cache[key] = self.rpn.anchor_generator(one, [f[:1] for f in feats])[0]
        return [cache[key]] * len(image_list.image_sizes)

    @torch.no_grad()
    def raw_proposals(self, images: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Per image: boxes (n, 4) float XYXY pixels and scores (n,) in [0, 1], after the RPN's own NMS.

        torchvision's ``RegionProposalNetwork.forward`` returns boxes without scores, so the same pieces are
        called here in the same order (head, anchors, decode, ``filter_proposals``).
        """
        image_list, feats, head = self._features(images)
        rpn = self.rpn
        objectness, deltas = head(list(feats.values()))
        anchors = self._anchors(image_list, list(feats.values()))
        num_per_level = [o[0].numel() for o in objectness]
        objectness, deltas = concat_box_prediction_layers(objectness, deltas)
        boxes = rpn.box_coder.decode(deltas.detach(), anchors).view(len(anchors), -1, 4)
        boxes, scores = rpn.filter_proposals(boxes, objectness, image_list.image_sizes, num_per_level)
        return boxes, scores


def weights_digest(path: str | Path) -> str:
    """The first 12 hex digits of the SHA-256 of a weights file: how datasets and checkpoints name the RPN
    their proposals came from (``proposal_source = "sim_rpn:<digest>"``)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:12]


def find_sim_rpn_weights(source: str, search: Sequence[str | Path] = ()) -> Path | None:
    """The weights file whose proposals a ``"sim_rpn:<digest>"`` source names: among ``search`` (files or
    folders) and the weights shipped with the package (the current default and the earlier versions kept for
    the datasets and policies made with them). None when no file has that digest or ``source`` is not a
    sim-RPN source."""
    if not source.startswith("sim_rpn:"):
        return None
    digest = source.split(":", 1)[1]
    candidates: list[Path] = []
    for entry in (*search, WEIGHTS_DIR):
        entry = Path(entry)
        candidates += sorted(entry.glob("*.pt")) if entry.is_dir() else [entry]
    for path in candidates:
        if path.exists() and weights_digest(path) == digest:
            return path
    return None


def saved_proposal_source(data: dict) -> str | None:
    """The proposal source a saved policy was trained with: the ``proposal_source`` its checkpoint payload
    records, else (files saved before checkpoints recorded it) the one its training dataset still names;
    None when neither says. With :func:`weights_for_source` this is the one resolver from a checkpoint to
    the RPN weights it acts with."""
    source = data.get("proposal_source")
    dataset = data.get("dataset")
    if source is None and dataset is not None and Path(dataset).exists():
        from viola_rl.data.hdf5 import open_dataset

        with open_dataset(dataset) as f:
            value = f["data"].attrs.get("proposal_source")
        source = value.decode() if isinstance(value, bytes) else (None if value is None else str(value))
    return source


def weights_for_source(source: str | None) -> Path | None:
    """The shipped weights that produced proposals of ``source`` (a dataset's or checkpoint's
    ``proposal_source``); None means the current default: when ``source`` is None, or (with a warning) when it
    names weights that are not shipped (then pass the proposal module yourself)."""
    if source is None:
        return None
    found = find_sim_rpn_weights(source)
    if found is None:
        logger.warning(
            "the training demos' proposals came from %s, which is none of the shipped RPN weights; acting with "
            "the shipped %s instead. Pass a proposal module (VIOLA(proposal_module=...), `viola-rl eval --rpn`) "
            "to act with the proposals the policy was trained on.",
            source,
            DEFAULT_WEIGHTS.name,
        )
    return found


def card_nms_iou(card: dict) -> float | None:
    """The IoU of the proposal filter's NMS that a weights card asks for (``proposal_nms_iou``; cards that
    predate the field were used with the default :data:`~viola_rl.proposals.base.NMS_IOU`)."""
    return card.get("proposal_nms_iou", NMS_IOU)


def _read_card(path: Path) -> dict:
    card = path.with_suffix(".json")
    return json.loads(card.read_text()) if card.exists() else {}


def read_rpn_state(path: str | Path, map_location: str = "cpu") -> dict:
    """The state dict of an RPN weights file (``torch.load(weights_only=True)``; a file that is not one is
    refused with :class:`~viola_rl.modules.saved.CheckpointError`)."""
    return load_weights_only(
        path, "RPN weights file", "pass a state dict saved by `viola-rl rpn pretrain`", map_location
    )


def load_pretrained_rpn(path: str | Path | None = None, map_location: str = "cpu") -> SimRPN:
    """The sim-pretrained RPN in eval mode, from ``path`` or the shipped weights.

    The file is a plain state dict (``torch.load(weights_only=True)``); its model configuration is read from the
    JSON card next to it (same name, ``.json``) when present.
    """
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.exists():
        raise FileNotFoundError(
            f"RPN weights not found at {path}. Train them with `viola-rl rpn pretrain` "
            f"or pass the path of a state dict saved by viola_rl.proposals.pretrain."
        )
    state = read_rpn_state(path, map_location)
    card = _read_card(path)
    model = SimRPN(**card.get("model_config", {}))
    model.load_state_dict(state)
    model.eval()
    return model.configure(nms_iou=card_nms_iou(card))


def pretrained_proposals(
    image_size: int, k: int, path: str | Path | None = None, map_location: str = "cpu"
) -> ProposalModel:
    """The sim-pretrained RPN configured for ``k`` boxes on ``image_size`` px frames.

    Frames smaller than the size the RPN was trained at (``image_size`` in its JSON card, else 128) are
    upsampled for it and the boxes scaled back (:class:`~viola_rl.proposals.base.ResizedProposals`).
    """
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    rpn = load_pretrained_rpn(path, map_location=map_location)
    card = _read_card(path)
    train_size = int(card.get("image_size", RPN_IMAGE_SIZE))
    model: ProposalModel = ResizedProposals(rpn, train_size) if image_size < train_size else rpn
    return model.configure(k=k, nms_iou=card_nms_iou(card))


def proposal_module_for(
    source: str | None, image_size: int, k: int, device: str | torch.device = "cpu"
) -> ProposalModule:
    """The proposal module a policy acts with when its training demos' proposals came from ``source`` (the
    ``proposal_source`` of its dataset or checkpoint, see :func:`saved_proposal_source`): the shipped weights
    that made them (:func:`weights_for_source`; the current default when unknown), for ``k`` boxes on
    ``image_size`` px frames, as a TensorDict module (``agentview_image`` -> ``proposals``, ``proposal_scores``).
    The one resolver from a saved policy to its proposals: the agent, the encoder's composition and the
    evaluation all come here."""
    return rpn_proposal_module(weights_for_source(source), image_size, k, device)


def rpn_proposal_module(
    weights: str | Path | None, image_size: int, k: int, device: str | torch.device = "cpu"
) -> ProposalModule:
    """The sim RPN of ``weights`` (None: the shipped default) as a TensorDict module for ``k`` boxes on
    ``image_size`` px frames (upsampled for the RPN below its training size)."""
    return ProposalModule(pretrained_proposals(image_size, k, weights)).to(device)
