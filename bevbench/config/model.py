"""The ``model`` section of the config: the common keys (which model, the shared backbone and its weights) and
one sub-section per registered model, ``model.<name>.<key>``, whose dataclass the model's own file registered
(:mod:`bevbench.models.registry`): ``model.cvt.dim``, ``model.unet.input_height``, ``model.lift.voxel_stride``.

The sections come from the registry when a :class:`ModelConfig` is made (that imports the model files, and
with them torch, the first time); ``import bevbench.config`` alone stays light.

Keys written before the registry existed (flat ``model.dim``, ``model.cvt_taps``, ``model.unet_input_height``,
``model.pretrained_file`` ...) are still accepted, in config files of old runs and in ``--set``: each model file
lists its old names (``legacy``), :func:`canonical_key` maps them. An old run's config without
``model.pretrained`` was trained from random weights (or its ``pretrained_file``) with the ImageNet
normalisation, and loads as such (:func:`load_model_section`).
"""
from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Any

from bevbench.config.parse import _set_field
from bevbench.errors import BevbenchError
from bevbench.models import registry

#: The ImageNet statistics (RGB, on [0, 1] values): the normalisation of every run made before ``model.pretrained``
#: (and timm's default for a backbone whose pretrained config names none).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
#: ``model.backbone_bn`` values: how the backbone's BatchNorm layers train.
BACKBONE_BN = ("train", "frozen")


@dataclass
class ModelConfig:
    """Which network, the shared backbone and its weights; ``model.<name>`` holds each registered model's options.

    ``name`` is a registered model (``bevbench.models.registry.names()``). ``pretrained``: ``none`` (random init) |
    ``imagenet`` (the backbone's ImageNet weights: from the package index for EfficientNet-Lite0/1/2, else timm's
    hub cache) | a path to a timm state dict of the full backbone (docs/models.md, "Backbone weights").
    ``image_mean`` / ``image_std``: the normalisation of the camera images, which follows the weights (timm's
    pretrained config of the backbone); empty until a run starts, which fills them in and logs them.
    """

    name: str = "cvt"
    # named bundle of deltas (MODEL_VARIANTS, applied by resolve() before the preset's and the user's keys):
    # "study" = the study / official CVT (the defaults) | "fast" = the CPU-oriented choices (docs/models.md)
    variant: str = "study"
    backbone: str = "efficientnet_b4"
    pretrained: str = "imagenet"  # the study: EfficientNet.from_pretrained('efficientnet-b4')
    image_mean: list[float] = field(default_factory=list)  # RGB on [0, 1]; empty: the weights' (filled at train time)
    image_std: list[float] = field(default_factory=list)
    # "train": the backbone's BatchNorms update their statistics and affine parameters (the study) | "frozen": they
    # keep the pretrained statistics (eval mode) and affine parameters (a lever of docs/training.md, not the study)
    backbone_bn: str = "train"

    def __post_init__(self) -> None:
        common = {f.name for f in dataclasses.fields(self)}
        for spec in registry.specs():
            if spec.name in common:
                raise BevbenchError(f"model name {spec.name!r} ({spec.module}) clashes with the common key model.{spec.name}",
                                    field="model.name")
            if not isinstance(getattr(self, spec.name, None), spec.config):
                setattr(self, spec.name, spec.config())

    def sections(self) -> dict[str, Any]:
        """``{model name: its options}`` for every registered model this config has a section of."""
        return {s.name: getattr(self, s.name) for s in registry.specs() if dataclasses.is_dataclass(getattr(self, s.name, None))}

    def options(self) -> Any:
        """The options of the selected model (``model.<name>``)."""
        spec = registry.get(self.name)
        sec = getattr(self, spec.name, None)
        return sec if isinstance(sec, spec.config) else spec.config()

    def to_dict(self) -> dict[str, Any]:
        """The common keys, then one nested dict per registered model's section (JSON-able)."""
        out = {f.name: copy.deepcopy(getattr(self, f.name)) for f in dataclasses.fields(self)}
        out.update({name: dataclasses.asdict(sec) for name, sec in self.sections().items()})
        out.update(copy.deepcopy(getattr(self, "_unregistered", {})))
        return out


def canonical_key(key: str) -> str:
    """``key`` with an old flat model key mapped onto its section: ``model.dim`` -> ``model.cvt.dim``,
    ``model.unet_taps`` -> ``model.unet.taps``, ``model.pretrained_file`` -> ``model.pretrained``; others as given."""
    parts = key.split(".")
    if len(parts) != 2 or parts[0] != "model":
        return key
    if parts[1] == "pretrained_file":
        return "model.pretrained"
    if parts[1] in {f.name for f in dataclasses.fields(ModelConfig)}:
        return key
    for spec in registry.specs():
        if parts[1] in spec.legacy:
            return f"model.{spec.name}.{spec.legacy[parts[1]]}"
    return key


def set_model_key(model: ModelConfig, key: str, value: Any) -> None:
    """Set ``model.<key>`` or ``model.<name>.<key>`` (``key`` canonical, see :func:`canonical_key`) on ``model``."""
    parts = key.split(".")
    if len(parts) == 2:
        if parts[1] == "pretrained" and value in ("", None):
            value = "none"
        _set_field(model, parts[1], value, key)
        return
    if len(parts) == 3:
        sec = getattr(model, parts[1], None)
        if sec is not None and dataclasses.is_dataclass(sec) and parts[1] in model.sections():
            _set_field(sec, parts[2], value, key)
            return
        raise BevbenchError(f"no model {parts[1]!r}; registered: {', '.join(registry.names())}", field=key)
    raise BevbenchError("unknown config key (expected model.key or model.<model name>.key)", field=key)


def load_model_section(model: ModelConfig, data: dict[str, Any]) -> None:
    """Fill ``model`` from the ``model`` dict of a config file (any version: old flat keys are mapped).

    A section of a model not registered here is kept as it is (written back by ``to_dict``), unless it is the
    selected model's, which could not be built anyway (the build names the unknown model)."""
    legacy = "pretrained" not in data  # written before model.pretrained: random init (or its file), ImageNet stats
    if legacy:
        model.pretrained = str(data.get("pretrained_file") or "none")
        model.image_mean, model.image_std = list(IMAGENET_MEAN), list(IMAGENET_STD)
    registered = set(model.sections())
    extra: dict[str, Any] = {}
    for k, v in data.items():
        if k == "pretrained_file":
            continue
        if isinstance(v, dict):
            if k in registered:
                for kk, vv in v.items():
                    set_model_key(model, f"model.{k}.{kk}", vv)
            else:
                extra[k] = copy.deepcopy(v)
            continue
        set_model_key(model, canonical_key(f"model.{k}"), v)
    if extra:
        model._unregistered = extra  # type: ignore[attr-defined]


def check_model_common(model: ModelConfig) -> None:
    """The common keys that need no model build: a registered name, a known BatchNorm mode, a normalisation of
    three positive values (when set)."""
    registry.require_name(model.name, "model")
    if model.backbone_bn not in BACKBONE_BN:
        raise BevbenchError(f"unknown mode {model.backbone_bn!r}; valid: {', '.join(BACKBONE_BN)}", field="model.backbone_bn")
    for key in ("image_mean", "image_std"):
        vals = getattr(model, key)
        if vals and (len(vals) != 3 or (key == "image_std" and any(float(v) <= 0 for v in vals))):
            raise BevbenchError(f"needs three values (R, G, B){' > 0' if key == 'image_std' else ''}, got {vals!r}",
                                field=f"model.{key}")
