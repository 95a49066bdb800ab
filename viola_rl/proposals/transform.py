"""Object proposals as a TorchRL env transform: the one way proposals travel with observations.

:class:`ProposalTransform` runs a proposal module (``agentview_image`` in, ``proposals`` (K, 4) XYXY pixels and
``proposal_scores`` (K,) out, e.g. :class:`~viola_rl.proposals.base.ProposalModule`) on every new frame, the
reset's included, and declares both entries in the observation spec. A policy then reads ``proposals`` from the
TensorDict like any other observation; in a :class:`~torchrl.envs.ParallelEnv` (or the evaluation's worker
processes) the proposals are computed inside the env workers next to the simulator, once per frame::

    env = TransformedEnv(make_env("sorting"), ProposalTransform(agent.get_proposal_module(), k=10))

Own class rather than ``torchrl.envs.transforms.ModuleTransform``: that one does not run on reset in the TorchRL
this library pins, so the first observation of an episode would have no proposals.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

__all__ = ["ProposalTransform", "propose_frame"]


class ProposalTransform(Transform):
    """Adds ``boxes_key`` (..., K, 4) float32 and, unless ``scores_key`` is None, ``scores_key`` (..., K) to every
    observation, from ``proposal_module`` run on ``image_key`` (..., 3, H, W) uint8 (any leading batch dims).

    Args:
        proposal_module: a TensorDict module reading ``image_key`` of (N, 3, H, W) frames and writing
            ``boxes_key`` (N, K, 4) (and ``scores_key`` (N, K)); put in eval mode, run without gradients, on
            the device of its weights.
        k: K, the boxes per frame it writes (declared in the spec).
        scores_key: None for a module that writes boxes only.
    """

    def __init__(
        self,
        proposal_module: nn.Module,
        k: int,
        image_key: str = "agentview_image",
        boxes_key: str = "proposals",
        scores_key: str | None = "proposal_scores",
    ) -> None:
        if int(k) < 1:
            raise ValueError(f"ProposalTransform needs k >= 1 proposals, got {k!r}")
        out_keys = [boxes_key] + ([scores_key] if scores_key is not None else [])
        super().__init__(in_keys=[image_key], out_keys=out_keys)
        self.proposal_module = proposal_module.eval()
        self.k = int(k)
        self.boxes_key, self.scores_key = boxes_key, scores_key

    @torch.no_grad()
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        img = next_tensordict.get(self.in_keys[0])
        lead = img.shape[:-3]
        flat = img.reshape(-1, *img.shape[-3:])
        # the module runs where its weights are (a GPU agent's RPN beside CPU envs); outputs come back here
        param = next(self.proposal_module.parameters(), None)
        if param is not None:
            flat = flat.to(param.device)
        out = self.proposal_module(TensorDict({self.in_keys[0]: flat}, [flat.shape[0]])).to(img.device)
        boxes = out.get(self.boxes_key)
        if boxes.shape[-2] != self.k:
            raise ValueError(
                f"the proposal module wrote {boxes.shape[-2]} boxes per frame; this transform has k={self.k}"
            )
        next_tensordict.set(self.boxes_key, boxes.reshape(*lead, self.k, 4).float())
        if self.scores_key is not None:
            scores = out.get(self.scores_key, None)
            if scores is None:
                raise KeyError(
                    f"the proposal module wrote no {self.scores_key!r}; pass scores_key=None to "
                    "ProposalTransform for a module that writes boxes only"
                )
            next_tensordict.set(self.scores_key, scores.reshape(*lead, self.k).float())
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        lead, device = observation_spec.shape, observation_spec.device
        observation_spec[self.boxes_key] = Unbounded((*lead, self.k, 4), dtype=torch.float32, device=device)
        if self.scores_key is not None:
            observation_spec[self.scores_key] = Unbounded((*lead, self.k), dtype=torch.float32, device=device)
        return observation_spec


@torch.no_grad()
def propose_frame(module: nn.Module, frame: torch.Tensor, size: int | None, where: str) -> torch.Tensor:
    """(K, 4) boxes of one (H, W, 3) uint8 workspace frame as it was rendered, before any resize.

    ``viola-rl propose`` made the training demos' proposals on the file's frames, of the side the policy
    records (``size``); the caller scales the boxes with the frame afterwards
    (:func:`~viola_rl.data.inputs.policy_inputs`), as it does for the demos. A frame of another size is refused
    (``where`` names it in the message): its boxes would differ from the ones training saw."""
    h, w = frame.shape[:2]
    if size is not None and (h, w) != (size, size):
        raise ValueError(
            f"{where} frames are {h}x{w} px, but the policy's training proposals were made on {size}x{size} px "
            f"frames; build the env with the dataset's camera size (camera_heights=camera_widths={size})"
        )
    param = next(module.parameters(), None)
    x = frame.permute(2, 0, 1)[None]
    x = x if param is None else x.to(param.device)
    out = module(TensorDict({"agentview_image": x}, [1]))
    return out.get("proposals")[0].float().cpu()
