"""How a resolved :class:`~bevbench.config.schema.Config` is made: the variants' bundles applied over the schema's
defaults (:func:`variant_deltas`), dotted overrides (:func:`apply_overrides`) and :func:`resolve` (defaults, then
the variants, then the preset's deltas, then the user's keys).

The top of the config package: it imports the schema, the presets and the value parsing, none of which imports it.
Everything here is re-exported by :mod:`bevbench.config` (import it from there).
"""
from __future__ import annotations

import copy
import dataclasses
from typing import Any

from bevbench.config.model import canonical_key, check_model_common, set_model_key
from bevbench.config.parse import _set_field, validate_channels
from bevbench.config.presets import PRESETS, VARIANT_KEY, VARIANTS
from bevbench.config.schema import Config
from bevbench.errors import BevbenchError, unknown_name


def variant_deltas(name: str, key: str = VARIANT_KEY) -> dict[str, Any]:
    """Every key any variant of ``key`` (``model.variant`` | ``generate.variant``) sets, at variant ``name``'s
    value (the default where ``name`` leaves it alone).

    So applying a variant over a config that already has another one (a sweep entry) fully replaces it.
    """
    bundles = VARIANTS[key]
    if name not in bundles:
        raise unknown_name(key, name, list(bundles))
    defaults = Config().flat()
    touched = sorted({k for deltas in bundles.values() for k in deltas})
    return {**{k: copy.deepcopy(defaults[k]) for k in touched}, **copy.deepcopy(bundles[name])}


def apply_overrides(cfg: Config, overrides: dict[str, Any]) -> Config:
    """Set dotted keys (``"train.epochs": 3``) on a copy of ``cfg``; ``None`` values are ignored.

    A ``model.variant`` key that changes the variant first applies the new variant's whole bundle
    (:func:`variant_deltas`), then the other keys; naming the variant ``cfg`` already has changes nothing.
    """
    cfg = copy.deepcopy(cfg)
    for vkey in VARIANTS:
        section, _, name = vkey.partition(".")
        if overrides.get(vkey) is not None and str(overrides[vkey]) != getattr(getattr(cfg, section), name):
            overrides = {**variant_deltas(str(overrides[vkey]), vkey), **overrides}
    for key, value in overrides.items():
        if value is None:
            continue
        if key == "preset":
            cfg.preset = value
            continue
        key = canonical_key(key)
        section_name, _, name = key.partition(".")
        if section_name == "model" and name:
            set_model_key(cfg.model, key, value)
            continue
        section = getattr(cfg, section_name, None)
        if not name or section is None or not dataclasses.is_dataclass(section):
            raise BevbenchError("unknown config key (expected section.key)", field=key)
        _set_field(section, name, value, key)
    cfg.bev.channels = validate_channels(cfg.bev.channels)
    check_model_common(cfg.model)
    return cfg


def resolve(preset: str = "paper", overrides: dict[str, Any] | None = None) -> Config:
    """The full config: defaults, then the variants' deltas (``model.variant``, ``generate.variant``), then the
    preset's other deltas, then ``overrides`` (dotted keys). Each variant is the one in ``overrides``, else the
    preset's, else the default (``study``); explicit keys, the preset's or the user's, override the variants' values."""
    if preset not in PRESETS:
        raise unknown_name("preset", preset, list(PRESETS))
    deltas, overrides = dict(PRESETS[preset]), dict(overrides or {})
    cfg = Config(preset=preset)
    for vkey in VARIANTS:
        section, _, name = vkey.partition(".")
        preset_variant, user_variant = deltas.pop(vkey, None), overrides.pop(vkey, None)
        variant = next(v for v in (user_variant, preset_variant, getattr(getattr(Config(), section), name)) if v is not None)
        cfg = apply_overrides(cfg, {vkey: variant})
    cfg = apply_overrides(cfg, deltas)
    return apply_overrides(cfg, overrides)
