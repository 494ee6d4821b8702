"""Models: the registry's built-in model files and one factory over them (all on the shared timm backbone).

``build_model(cfg.model, cfg.bev, n_cameras, (H, W))`` returns the ``nn.Module`` of the registered model
``cfg.model.name`` (:mod:`bevbench.models.registry`), whose ``forward(batch)`` maps the batch dict (``images
[B,N,3,H,W]``, ``intrinsics [B,N,3,3]``, ``extrinsics [B,N,4,4]``, ``trajectory [B,1,h,w]``) to logits
``[B,C,h,w]`` (one per ``cfg.bev.channels``: road, lane, route, optionally vehicle, pedestrian) on the BEV grid of
``cfg.bev``. The model's own options are the section ``cfg.model.<name>`` (its registered dataclass).

Adding a model: one file here that registers itself (``@register_model("name", config=NameConfig)`` on its
builder) and one import line in :func:`register_builtin_models`. Importing this package is cheap: the model files
(torch, timm) are imported when the registry is first asked for its models.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Sequence

from bevbench.errors import BevbenchError
from bevbench.models.registry import BuildSpec, get, names, register_model, specs

if TYPE_CHECKING:  # pragma: no cover
    from torch import nn


def register_builtin_models() -> None:
    """Import the built-in model files: each one's ``@register_model`` runs on import (one line per model)."""
    from bevbench.models import cvt  # noqa: F401  Cross-View Transformer (the study)
    from bevbench.models import unet  # noqa: F401  UNet baseline (the study)
    from bevbench.models import lift  # noqa: F401  Simple-BEV-style lifting with the calibration (beyond the study)


def count_parameters(model: "nn.Module") -> int:
    """Number of parameters (all of them, trainable or not) of ``model``."""
    return int(sum(p.numel() for p in model.parameters()))


def build_backbone(name: str = "efficientnet_b4", *, pretrained: str = "none", pretrained_file: str = "", in_chans: int = 3,
                   out_indices: Sequence[int] = (2, 4)) -> "nn.Module":
    """Truncated timm backbone; see :func:`bevbench.models.backbone.build_backbone` (``pretrained_file``: the older
    keyword for a weights file)."""
    from bevbench.models.backbone import build_backbone as _build

    return _build(name, pretrained=pretrained, pretrained_file=pretrained_file, in_chans=in_chans, out_indices=out_indices)


def _check(bev_cfg: Any, n_cameras: int, image_size: tuple[int, int]) -> None:
    if n_cameras <= 0:
        raise BevbenchError(f"needs at least one camera, got {n_cameras}", field="loader.cameras")
    if len(image_size) != 2 or min(image_size) <= 0:
        raise BevbenchError(f"bad image size {image_size!r}", field="loader.image_height")
    if bev_cfg.height <= 0 or bev_cfg.width <= 0 or bev_cfg.resolution <= 0:
        raise BevbenchError("BEV grid size and resolution must be positive", field="bev.height")


def build_spec(model_cfg: Any, bev_cfg: Any, n_cameras: int, image_size: tuple[int, int],
               camera_names: Sequence[str] = (), *, init_weights: bool = True) -> BuildSpec:
    """The :class:`BuildSpec` of ``model_cfg`` (a ``ModelConfig``: ``name``, ``backbone``, ``pretrained`` and one
    section per registered model) for ``n_cameras`` images of ``image_size`` = (H, W) on the grid of ``bev_cfg``.
    ``init_weights=False`` builds with random backbone weights whatever ``model.pretrained`` says (a checkpoint's
    weights are loaded over them next: no weights file, hub or wheel is needed to load a trained run)."""
    from bevbench.geometry import BevGrid

    spec = get(model_cfg.name)
    _check(bev_cfg, n_cameras, image_size)
    options = getattr(model_cfg, spec.name, None)
    if options is None:
        options = spec.config()
    grid = BevGrid(bev_cfg.height, bev_cfg.width, bev_cfg.resolution, bev_cfg.ego_offset_px)
    build = BuildSpec(grid, (int(image_size[0]), int(image_size[1])), int(n_cameras), tuple(camera_names),
                      len(bev_cfg.channels), str(model_cfg.backbone),
                      str(model_cfg.pretrained) if init_weights else "none", options)
    if spec.check is not None:
        spec.check(options, build)
    return build


def build_model(model_cfg: Any, bev_cfg: Any, n_cameras: int, image_size: tuple[int, int],
                camera_names: Sequence[str] = (), *, init_weights: bool = True) -> "nn.Module":
    """The network of the registered model ``model_cfg.name`` for ``n_cameras`` images of ``image_size`` = (H, W)
    pixels and the BEV grid of ``bev_cfg``. ``forward(batch) -> logits [B,C,h,w]``, C = ``len(bev_cfg.channels)``.

    Unknown names or inconsistent options raise :class:`BevbenchError` naming the key (:func:`build_spec`).
    """
    build = build_spec(model_cfg, bev_cfg, n_cameras, image_size, camera_names, init_weights=init_weights)
    return get(model_cfg.name).builder(build)


__all__ = ["BuildSpec", "build_model", "build_spec", "build_backbone", "count_parameters", "get", "names",
           "register_model", "register_builtin_models", "specs"]
