"""Models: one factory over the Cross-View Transformer and the UNet baseline (both on the shared backbone).

``build_model(cfg.model, cfg.bev, n_cameras, (H, W))`` returns an ``nn.Module`` whose ``forward(batch)`` maps the
batch dict (``images [B,N,3,H,W]``, ``intrinsics [B,N,3,3]``, ``extrinsics [B,N,4,4]``, ``trajectory [B,1,h,w]``)
to logits ``[B,C,h,w]`` (one per ``cfg.bev.channels``: road, lane, route, optionally vehicle, pedestrian) on the BEV
grid of ``cfg.bev``. torch/timm are imported lazily.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Sequence

from bevbench.errors import BevbenchError, unknown_name

if TYPE_CHECKING:  # pragma: no cover
    from torch import nn

#: Valid ``model.name`` values.
MODELS = ("cvt", "unet")
#: Valid ``model.trajectory`` values (CVT trajectory conditioning).
TRAJECTORY_MODES = ("query", "camera")


def count_parameters(model: "nn.Module") -> int:
    """Number of parameters (all of them, trainable or not) of ``model``."""
    return int(sum(p.numel() for p in model.parameters()))


def build_backbone(name: str = "efficientnet_b4", *, pretrained_file: str = "", in_chans: int = 3,
                   out_indices: Sequence[int] = (2, 4)) -> "nn.Module":
    """Truncated timm backbone; see :func:`bevbench.models.backbone.build_backbone`."""
    from bevbench.models.backbone import build_backbone as _build

    return _build(name, pretrained_file=pretrained_file, in_chans=in_chans, out_indices=out_indices)


def _check(model_cfg: Any, bev_cfg: Any, n_cameras: int, image_size: tuple[int, int]) -> None:
    def positive_list(values, key: str) -> None:
        if not values or any(int(v) <= 0 for v in values):
            raise BevbenchError(f"needs a non-empty list of positive integers, got {values!r}", field=key)

    if model_cfg.name == "cvt":
        if model_cfg.trajectory not in TRAJECTORY_MODES:
            raise unknown_name("model.trajectory", model_cfg.trajectory, TRAJECTORY_MODES)
        if model_cfg.dim <= 0 or model_cfg.heads <= 0 or model_cfg.dim % model_cfg.heads:
            raise BevbenchError(f"dim {model_cfg.dim} must be a positive multiple of heads {model_cfg.heads}",
                                field="model.dim")
        if model_cfg.dim % 4:
            raise BevbenchError(f"dim {model_cfg.dim} must be a multiple of 4 (bottleneck width dim/4)",
                                field="model.dim")
        if model_cfg.bev_query <= 0:
            raise BevbenchError(f"must be positive, got {model_cfg.bev_query}", field="model.bev_query")
        if model_cfg.cvt_refine_blocks < 0:
            raise BevbenchError("must be >= 0", field="model.cvt_refine_blocks")
        positive_list(model_cfg.decoder_channels, "model.decoder_channels")
        if not model_cfg.cvt_taps:
            raise BevbenchError("needs at least one backbone tap", field="model.cvt_taps")
        hw = (int(model_cfg.cvt_image_height), int(model_cfg.cvt_image_width))
        if min(hw) < 0 or (min(hw) == 0) != (max(hw) == 0):
            raise BevbenchError(f"CVT input size must be 0 x 0 (no resize) or both positive, got {hw[0]} x {hw[1]}",
                                field="model.cvt_image_height")
    else:
        positive_list(model_cfg.unet_decoder_channels, "model.unet_decoder_channels")
        if model_cfg.unet_input_height <= 0 or model_cfg.unet_input_width <= 0:
            raise BevbenchError("UNet input size must be positive", field="model.unet_input_height")
        if not model_cfg.unet_taps:
            raise BevbenchError("needs at least one backbone tap", field="model.unet_taps")
    if n_cameras <= 0:
        raise BevbenchError(f"needs at least one camera, got {n_cameras}", field="loader.cameras")
    if len(image_size) != 2 or min(image_size) <= 0:
        raise BevbenchError(f"bad image size {image_size!r}", field="loader.image_height")
    if bev_cfg.height <= 0 or bev_cfg.width <= 0 or bev_cfg.resolution <= 0:
        raise BevbenchError("BEV grid size and resolution must be positive", field="bev.height")


def build_model(model_cfg: Any, bev_cfg: Any, n_cameras: int,
                image_size: tuple[int, int]) -> "nn.Module":
    """The network named by ``model_cfg.name`` ("cvt" | "unet") for ``n_cameras`` images of ``image_size``
    = (H, W) pixels and the BEV grid of ``bev_cfg``. ``forward(batch) -> logits [B,C,h,w]``, C = ``len(bev_cfg.channels)``.

    The CVT works for any number of cameras at run time (``n_cameras`` is only checked); the UNet stacks exactly
    ``n_cameras`` images. Unknown names or inconsistent fields raise :class:`BevbenchError` naming the field.
    """
    if model_cfg.name not in MODELS:
        raise unknown_name("model.name", model_cfg.name, MODELS)
    _check(model_cfg, bev_cfg, n_cameras, image_size)
    from bevbench.geometry import BevGrid

    grid = BevGrid(bev_cfg.height, bev_cfg.width, bev_cfg.resolution, bev_cfg.ego_offset_px)
    if model_cfg.name == "cvt":
        from bevbench.models.cvt import CrossViewTransformer

        return CrossViewTransformer(
            grid,
            (int(image_size[0]), int(image_size[1])),
            input_hw=(int(model_cfg.cvt_image_height), int(model_cfg.cvt_image_width)),
            backbone=model_cfg.backbone,
            pretrained_file=model_cfg.pretrained_file,
            taps=tuple(int(t) for t in model_cfg.cvt_taps),
            dim=model_cfg.dim,
            heads=model_cfg.heads,
            query_side=model_cfg.bev_query,
            refine_blocks=model_cfg.cvt_refine_blocks,
            decoder_channels=tuple(int(c) for c in model_cfg.decoder_channels),
            trajectory=model_cfg.trajectory,
            out_channels=len(bev_cfg.channels),
        )
    from bevbench.models.unet import UNet

    return UNet(
        grid,
        n_cameras,
        input_hw=(model_cfg.unet_input_height, model_cfg.unet_input_width),
        backbone=model_cfg.backbone,
        pretrained_file=model_cfg.pretrained_file,
        taps=tuple(int(t) for t in model_cfg.unet_taps),
        decoder_channels=tuple(int(c) for c in model_cfg.unet_decoder_channels),
        out_channels=len(bev_cfg.channels),
    )


__all__ = ["MODELS", "TRAJECTORY_MODES", "build_model", "build_backbone", "count_parameters"]
