"""The model registry: one file per model, each registering its name, its own config dataclass and its builder.

A model file (``bevbench/models/cvt.py``, ``unet.py``, ``lift.py``, or a test's tiny model) declares::

    @dataclass
    class LiftConfig:          # the model's own section of the resolved config: ``model.lift.<key>``
        voxel_stride: int = 2
        ...

    @register_model("lift", config=LiftConfig, summary="Simple-BEV-style voxel lifting with the calibration")
    def build_lift(spec: BuildSpec) -> nn.Module:
        return LiftNet(spec.grid, spec.image_hw, ..., **dataclasses.asdict(spec.options))

and :func:`bevbench.models.register_builtin_models` imports the file (the one registration line). The registry
itself imports nothing heavy (no torch), so the config layer can ask it for the sections' dataclasses; the
model files are imported by :func:`load_builtin` when the registry is first asked for its models (when a
:class:`~bevbench.config.Config` is first instantiated).

Every consumer (``train --model``, the sweep grid, evaluate, the report, robustness, the findings and
``benchmarks/models.py``) takes the names from :func:`names` / :func:`get`; nothing outside the model files and
the study grid's definition lists the models.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable

from bevbench.errors import BevbenchError, unknown_name


@dataclass(frozen=True)
class BuildSpec:
    """What a builder gets: the BEV grid (:class:`bevbench.geometry.BevGrid`), the loader's image size ``(H, W)``,
    the number of cameras and their names (loader order), the number of output channels (``bev.channels``), the
    shared backbone's timm name and weights (``model.backbone``, ``model.pretrained``), and ``options``: the
    model's own config section (an instance of the dataclass it registered)."""

    grid: Any
    image_hw: tuple[int, int]
    n_cameras: int
    camera_names: tuple[str, ...]
    out_channels: int
    backbone: str
    pretrained: str
    options: Any


@dataclass(frozen=True)
class ModelSpec:
    """One registered model: ``name`` (``model.name``, the ``{model}`` of run names), its config dataclass,
    its builder ``(BuildSpec) -> nn.Module``, a one-line ``summary`` (docs, ``--help``), ``legacy``: old flat
    ``model.<key>`` names of its options (config files and ``--set`` keys written before the registry) mapped
    to its field names, and ``check``: an optional ``(options, BuildSpec) -> None`` raising
    :class:`BevbenchError` on inconsistent options before anything is built."""

    name: str
    config: type
    builder: Callable[[BuildSpec], Any]
    summary: str = ""
    legacy: dict[str, str] = field(default_factory=dict)
    check: Callable[[Any, BuildSpec], None] | None = None
    module: str = ""


_REGISTRY: dict[str, ModelSpec] = {}
_LOADED = False


def register_model(name: str, *, config: type, summary: str = "", legacy: dict[str, str] | None = None,
                   check: Callable[[Any, BuildSpec], None] | None = None, replace: bool = False):
    """Decorator registering ``builder`` as model ``name`` with its config dataclass ``config``.

    ``name`` must be a lower-case identifier (it becomes the config section ``model.<name>`` and the first part of
    run names; the config layer refuses one that clashes with a common ``model.*`` key). Registering a taken
    name is an error unless ``replace`` (tests)."""
    if not name.isidentifier() or name != name.lower() or "-" in name:
        raise ValueError(f"model name {name!r} must be a lower-case identifier")
    if not dataclasses.is_dataclass(config):
        raise TypeError(f"model {name!r}: config must be a dataclass, got {config!r}")

    def wrap(builder: Callable[[BuildSpec], Any]) -> Callable[[BuildSpec], Any]:
        if name in _REGISTRY and not replace and _REGISTRY[name].builder is not builder:
            raise ValueError(f"model {name!r} is registered already (by {_REGISTRY[name].module})")
        _REGISTRY[name] = ModelSpec(name, config, builder, summary, dict(legacy or {}), check,
                                    getattr(builder, "__module__", ""))
        return builder

    return wrap


def unregister_model(name: str) -> None:
    """Remove a registration (tests that register a tiny model clean up with it)."""
    _REGISTRY.pop(name, None)


def load_builtin() -> None:
    """Import the built-in model files (:func:`bevbench.models.register_builtin_models`), which register
    themselves; idempotent."""
    global _LOADED
    if not _LOADED:
        from bevbench.models import register_builtin_models

        register_builtin_models()
        _LOADED = True


def names() -> tuple[str, ...]:
    """Registered model names, in registration order."""
    load_builtin()
    return tuple(_REGISTRY)


def get(name: str, field_name: str = "model.name") -> ModelSpec:
    """The :class:`ModelSpec` of ``name``; an unknown name is a one-line :class:`BevbenchError` listing the valid ones."""
    load_builtin()
    if name not in _REGISTRY:
        raise unknown_name(field_name, name, list(_REGISTRY))
    return _REGISTRY[name]


def specs() -> list[ModelSpec]:
    """Every registered :class:`ModelSpec`, in registration order."""
    load_builtin()
    return list(_REGISTRY.values())


def require_name(name: str, field_name: str = "model.name") -> str:
    """``name`` if registered, else the one-line error."""
    get(name, field_name)
    return name


__all__ = ["BuildSpec", "ModelSpec", "register_model", "unregister_model", "load_builtin", "names", "get", "specs",
           "require_name", "BevbenchError"]
