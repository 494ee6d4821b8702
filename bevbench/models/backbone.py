"""The shared image backbone: a timm EfficientNet truncated for real to the blocks whose outputs are used.

Tap indices (``out_indices``) count like timm's ``extra_blocks=True`` convention: ``0`` is the stem and
``i >= 1`` is the output of ``blocks[i - 1]``. For ``efficientnet_b4``:

====== ======= ======== ===========================================
index  stride  channels note
====== ======= ======== ===========================================
0      2       48       stem
1      2       24
2      4       32       official CVT ``reduction_2`` (scale 1)
3      8       56
4      16      112      official CVT ``reduction_4`` (scale 2)
5      16      160      timm stage end (``features_only`` index 3)
6      32      272
7      32      448      timm stage end (``features_only`` index 4)
====== ======= ======== ===========================================

Blocks after the deepest tap, ``conv_head``/``bn2`` and the classifier are removed with timm's
``prune_intermediate_layers`` (their parameters no longer exist), so a CVT tapping (2, 4) holds 1.33 M of the
full model's 19.3 M parameters. Weights (``pretrained`` = ``none`` | ``imagenet`` | a path, see
:mod:`bevbench.models.pretrained`) are loaded into the *full* model, checked tensor by tensor, before the
truncation; ``Backbone.weights`` says which (source, sha256, normalisation).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
from torch import nn

from bevbench.errors import BevbenchError
from bevbench.models.pretrained import Weights, load_weights, resolve_weights


class Backbone(nn.Module):
    """Truncated timm model returning a list of feature maps, one per tap in ``out_indices``.

    Attributes ``channels`` and ``reductions`` (strides w.r.t. the input, pixels) list each tap's output;
    ``weights`` the :class:`~bevbench.models.pretrained.Weights` it was built with.
    ``forward(x [B,C,H,W]) -> [f_i [B, channels[i], ~H/reductions[i], ~W/reductions[i]], ...]``.
    """

    def __init__(self, model: nn.Module, out_indices: Sequence[int], weights: Weights | None = None):
        super().__init__()
        self.model = model
        self.weights = weights  # what was loaded (for logging: weights.source, weights.sha256, mean/std)
        self.out_indices = list(out_indices)
        self.channels = [self._tap_channels(i) for i in self.out_indices]
        self.reductions = [self._tap_reduction(i) for i in self.out_indices]

    def _tap_channels(self, index: int) -> int:
        if index == 0:
            return int(self.model.conv_stem.out_channels)
        return int(self.model.blocks[index - 1][-1].feature_info("bottleneck")["num_chs"])

    def _tap_reduction(self, index: int) -> int:
        def stride(conv: nn.Module) -> int:
            s = getattr(conv, "stride", 1)
            return int(s[0] if isinstance(s, (tuple, list)) else s)

        red = stride(self.model.conv_stem)
        for stage in list(self.model.blocks)[:index]:
            for block in stage:
                for mod in block.modules():
                    if isinstance(mod, nn.Conv2d):
                        red *= stride(mod)
        return red

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """x [B,C,H,W] (ImageNet-normalised) -> list of feature maps [B,C_i,H_i,W_i]."""
        return self.model.forward_intermediates(
            x, indices=self.out_indices, extra_blocks=True, intermediates_only=True
        )


def build_backbone(
    name: str = "efficientnet_b4",
    *,
    pretrained: str | Path | Weights = "none",
    pretrained_file: str | Path = "",
    in_chans: int = 3,
    out_indices: Sequence[int] = (2, 4),
) -> Backbone:
    """timm ``name`` truncated after the deepest of ``out_indices`` (module docstring for the indexing).

    ``pretrained``: ``none`` (random init) | ``imagenet`` | a path to a timm state dict of the *full* model, or
    an already resolved :class:`Weights` (:func:`bevbench.models.pretrained.resolve_weights`).
    ``pretrained_file``: the older keyword, a path (errors then name ``model.pretrained_file``).
    With ``in_chans != 3`` the pretrained stem is adapted as timm does (repeats/scales its RGB filters).
    A missing, unreadable or mismatched file, an unknown timm name or bad indices raise :class:`BevbenchError`.
    """
    import timm

    if not timm.is_model(name):
        raise BevbenchError(f"unknown timm backbone {name!r}", field="model.backbone")
    idx = sorted(set(int(i) for i in out_indices))
    if not idx or idx[0] < 0:
        raise BevbenchError(f"bad backbone taps {list(out_indices)}", field="model.backbone taps")
    if pretrained_file:
        if not isinstance(pretrained, Weights) and str(pretrained).strip().lower() not in ("", "none"):
            raise BevbenchError("give pretrained or pretrained_file, not both", field="model.pretrained_file")
        pretrained = pretrained_file
        field = "model.pretrained_file"
    else:
        field = "model.pretrained"
    weights = pretrained if isinstance(pretrained, Weights) else resolve_weights(name, pretrained, field=field)
    if weights.backbone != name:
        raise BevbenchError(f"weights resolved for {weights.backbone}, not {name}", field=field)
    model = timm.create_model(name, pretrained=False, in_chans=int(in_chans))
    if not hasattr(model, "prune_intermediate_layers") or not hasattr(model, "blocks"):
        raise BevbenchError(f"backbone {name!r} is not an EfficientNet-style timm model", field="model.backbone")
    n_taps = len(model.blocks) + 1
    if idx[-1] >= n_taps:
        raise BevbenchError(f"backbone tap {idx[-1]} out of range 0..{n_taps - 1} for {name}",
                            field="model.backbone taps")
    load_weights(model, weights)  # full model first, then truncation
    kept = model.prune_intermediate_layers(idx, prune_norm=True, prune_head=True, extra_blocks=True)
    return Backbone(model, kept, weights)
