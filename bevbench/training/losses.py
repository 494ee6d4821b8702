"""BEV losses: sigmoid focal and L1-on-probabilities, per channel (``bev.channels``: road, lane, route, optionally
vehicle, pedestrian), with channel weights.

Both losses take logits ``[B,C,h,w]`` and binary targets ``[B,C,h,w]`` (float {0,1}) and return
``(total, per_channel)`` where ``per_channel`` is ``[C]`` (one scalar per channel, logged as
``{split}/loss_road`` ...) and ``total = sum_c w_c * per_channel_c / sum_c w_c`` (weights from
``train.channel_weights``; only their ratios matter).

Normalisation of the focal loss (``train.focal_norm``; see docs/training.md):

* ``"positives"`` (default): per channel, the summed focal loss over the batch divided by the number of
  positive pixels of that channel in the batch (at least 1), as RetinaNet normalises by the number of
  foreground anchors. With focal weighting the loss is dominated by positives and hard negatives, whose count
  scales with the positives, so each channel contributes on the same footing however sparse it is: lane
  markings (~2-5 % of the grid) are not drowned by the road channel (~30-50 %).
* ``"mean"``: per channel mean over all pixels (the official CVT code's reduction).

The L1 loss is the per-channel mean of ``|sigmoid(logits) - target|`` over pixels (the paper's L1 baseline).

Positive weights (``train.pos_weights``, one per channel, default 1 = the study's unweighted losses) multiply
the loss of a channel's *positive* pixels, like ``BCEWithLogitsLoss(pos_weight=...)``: a weight ``w`` moves the
loss's optimum from predicting a pixel positive at a 50 % posterior to ``1 / (1 + w)`` (for L1 on
probabilities exactly; for the focal loss approximately), i.e. it trades lane precision for recall at the fixed
0.5 threshold. The ``quick`` CPU preset uses it for lanes (docs/training.md says why and what it costs).

With more than three channels, ``train.channel_weights`` / ``train.pos_weights`` give one value per channel, or
one for all, or the study's three (the extra channels then get 1; :func:`bevbench.config.per_channel`).
"""
from __future__ import annotations

import math

import torch
from torch import nn
from torchvision.ops import sigmoid_focal_loss

from bevbench.errors import BevbenchError, unknown_name

#: Loss names accepted by ``train.loss``.
LOSSES = ("focal", "l1")
#: Normalisations accepted by ``train.focal_norm``.
FOCAL_NORMS = ("positives", "mean")
NUM_CHANNELS = 3


def _check_weights(weights, n: int = NUM_CHANNELS, field: str = "train.channel_weights") -> list[float]:
    try:
        w = [float(v) for v in weights]
    except (TypeError, ValueError) as exc:
        raise BevbenchError(f"expected {n} numbers, got {weights!r}", field=field) from exc
    if len(w) != n:
        raise BevbenchError(f"expected {n} weights (one per channel), got {len(w)}", field=field)
    if any(not math.isfinite(v) or v < 0 for v in w) or sum(w) <= 0:
        raise BevbenchError(f"weights must be finite, >= 0 and not all 0, got {w}", field=field)
    return w


class BevLoss(nn.Module):
    """Base class: per-channel loss ``[C]`` combined with channel weights into one scalar; ``pos_weights`` [C]
    scale each channel's positive pixels (module docstring). C = ``len(channel_weights)``."""

    def __init__(self, channel_weights=(1.0, 1.0, 1.0), pos_weights=(1.0, 1.0, 1.0)):
        super().__init__()
        n = len(list(channel_weights)) if not isinstance(channel_weights, (str, bytes)) else NUM_CHANNELS
        w = torch.tensor(_check_weights(channel_weights, n), dtype=torch.float32)
        self.register_buffer("weights", w / w.sum(), persistent=False)
        pw = _check_weights(pos_weights, n, field="train.pos_weights")
        if any(v <= 0 for v in pw):
            raise BevbenchError(f"positive weights must be > 0, got {pw}", field="train.pos_weights")
        self.register_buffer("pos_weights", torch.tensor(pw, dtype=torch.float32).view(1, -1, 1, 1), persistent=False)  # [1,C,1,1]
        self.weighted = any(v != 1.0 for v in pw)

    def pixel_weights(self, target: torch.Tensor) -> torch.Tensor | None:
        """``1 + (w_c - 1) * target`` ``[B,C,h,w]`` (None when every positive weight is 1)."""
        if not self.weighted:
            return None
        return 1.0 + (self.pos_weights - 1.0) * target  # [B,C,h,w]

    def per_channel(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Per-channel loss ``[C]`` for logits and targets ``[B,C,h,w]``."""
        raise NotImplementedError

    def forward(self, logits: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """logits, target ``[B,C,h,w]`` -> (total scalar, per-channel ``[C]``)."""
        if logits.shape != target.shape:
            raise ValueError(f"logits {tuple(logits.shape)} and target {tuple(target.shape)} differ")
        if logits.shape[1] != self.weights.numel():
            raise ValueError(f"the loss has {self.weights.numel()} channel weights, logits have {logits.shape[1]} channels")
        per = self.per_channel(logits.float(), target.float())  # [C]
        return (per * self.weights).sum(), per


class FocalLoss(BevLoss):
    """``torchvision.ops.sigmoid_focal_loss`` per channel; ``alpha < 0`` disables class weighting."""

    def __init__(self, alpha: float = -1.0, gamma: float = 2.0, norm: str = "positives", channel_weights=(1.0, 1.0, 1.0),
                 pos_weights=(1.0, 1.0, 1.0)):
        super().__init__(channel_weights, pos_weights)
        if norm not in FOCAL_NORMS:
            raise unknown_name("train.focal_norm", norm, FOCAL_NORMS)
        if not math.isfinite(gamma) or gamma < 0:
            raise BevbenchError(f"must be >= 0, got {gamma}", field="train.focal_gamma")
        if not math.isfinite(alpha) or alpha > 1:
            raise BevbenchError(f"must be in [0, 1] (or < 0 to disable), got {alpha}", field="train.focal_alpha")
        self.alpha, self.gamma, self.norm = float(alpha), float(gamma), norm

    def per_channel(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        loss = sigmoid_focal_loss(logits, target, alpha=self.alpha, gamma=self.gamma, reduction="none")  # [B,C,h,w]
        pw = self.pixel_weights(target)
        if pw is not None:
            loss = loss * pw  # [B,C,h,w]
        if self.norm == "mean":
            return loss.mean(dim=(0, 2, 3))  # [C]
        positives = target.sum(dim=(0, 2, 3)).clamp(min=1.0)  # [C]
        return loss.sum(dim=(0, 2, 3)) / positives  # [C]


class L1Loss(BevLoss):
    """Mean absolute error between ``sigmoid(logits)`` and the binary targets, per channel."""

    def per_channel(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        err = (torch.sigmoid(logits) - target).abs()  # [B,C,h,w]
        pw = self.pixel_weights(target)
        if pw is not None:
            err = err * pw
        return err.mean(dim=(0, 2, 3))  # [C]


def build_loss(train_cfg, channels=("road", "lane", "route")) -> BevLoss:
    """The loss named by ``train_cfg.loss`` ("focal" | "l1"), configured from the TrainConfig section, for the BEV
    ``channels`` (``bev.channels``; weights broadcast by :func:`bevbench.config.per_channel`)."""
    from bevbench.config import per_channel

    channels = list(channels)
    cw = per_channel(train_cfg.channel_weights, channels, "train.channel_weights")
    pw = per_channel(train_cfg.pos_weights, channels, "train.pos_weights")
    if train_cfg.loss == "focal":
        return FocalLoss(train_cfg.focal_alpha, train_cfg.focal_gamma, train_cfg.focal_norm, cw, pw)
    if train_cfg.loss == "l1":
        return L1Loss(cw, pw)
    raise unknown_name("loss", train_cfg.loss, LOSSES)
