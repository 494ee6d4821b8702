"""Parsing and checking of :mod:`bevbench.config` values: one dotted key's value (``--set key=value``, coerced to
the field's type), route lists (``Town01:01-09,Town02:all``) and the BEV channel list.

Works on any dataclass section and imports nothing of bevbench but its errors (the schema and the overrides
build on it). Everything public here is re-exported by :mod:`bevbench.config` (import it from there).
"""
from __future__ import annotations

import dataclasses
import json
from typing import Any

from bevbench.errors import BevbenchError

#: The study's BEV channels (always first, in this order) and the optional dynamic ones after them (in this
#: order; bevbench/towns/actors.py DYNAMIC_CHANNELS).
STUDY_CHANNELS = ("road", "lane", "route")
OPTIONAL_CHANNELS = ("vehicle", "pedestrian")


def validate_channels(channels: Any, field: str = "bev.channels") -> list[str]:
    """``bev.channels`` checked: exactly road, lane, route first, then any of vehicle, pedestrian (each at most
    once, in that order). Returns it as a list of str; anything else is a :class:`BevbenchError` naming ``field``
    and the bad entry."""
    if isinstance(channels, str) or not isinstance(channels, (list, tuple)):
        raise BevbenchError(f"must be a list of channel names, got {channels!r}", field=field)
    names = [str(c) for c in channels]
    for i, want in enumerate(STUDY_CHANNELS):
        if i >= len(names) or names[i] != want:
            got = repr(names[i]) if i < len(names) else "nothing"
            raise BevbenchError(f"entry {i} is {got}, expected {want!r} (the list starts with road, lane, route)", field=field)
    rest, allowed = names[len(STUDY_CHANNELS):], list(OPTIONAL_CHANNELS)
    for name in rest:
        if name not in allowed:
            why = "repeated or out of order" if name in OPTIONAL_CHANNELS or name in STUDY_CHANNELS else "unknown channel"
            raise BevbenchError(f"bad entry {name!r} ({why}); after road, lane, route come any of "
                                f"{', '.join(OPTIONAL_CHANNELS)}, each at most once, in that order", field=field)
        allowed = allowed[allowed.index(name) + 1:]
    return names


def per_channel(values: Any, channels: list[str], field: str) -> list[float]:
    """A per-channel list (``train.pos_weights``, ``train.channel_weights``) for ``channels``: as given when its
    length matches; one value is broadcast to every channel; the study's three values (length 3) with extra
    channels give those channels 1. Any other length is a :class:`BevbenchError` naming ``field``."""
    try:
        vals = [float(v) for v in values]
    except (TypeError, ValueError) as exc:
        raise BevbenchError(f"expected a list of numbers, got {values!r}", field=field) from exc
    n = len(channels)
    if len(vals) == n:
        return vals
    if len(vals) == 1:
        return vals * n
    if len(vals) == len(STUDY_CHANNELS) and n > len(vals):
        return vals + [1.0] * (n - len(vals))
    raise BevbenchError(f"{len(vals)} values for {n} channels ({', '.join(channels)}); give one per channel, one for all, "
                        f"or three (road, lane, route; the other channels then get 1)", field=field)


def _coerce(current: Any, value: Any, key: str) -> Any:
    """Convert an override (often a CLI string) to the type of the field's current value."""
    if not isinstance(value, str) or isinstance(current, str):
        return value
    try:
        if isinstance(current, bool):
            low = value.lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError(value)
        if isinstance(current, int):
            return int(value)
        if isinstance(current, float):
            return float(value)
        if isinstance(current, list):
            parsed = json.loads(value) if value.strip().startswith("[") else [v for v in value.split(",") if v]
            if current and isinstance(current[0], (int, float)):
                parsed = [type(current[0])(v) for v in parsed]
            return parsed
    except ValueError as exc:
        raise BevbenchError(f"cannot parse {value!r} as {type(current).__name__}", field=key) from exc
    return value


def _set_field(section: Any, name: str, value: Any, key: str) -> None:
    if not hasattr(section, name) or name.startswith("_"):
        valid = [f.name for f in dataclasses.fields(section)]
        raise BevbenchError(f"unknown config key; valid keys here: {', '.join(valid)}", field=key)
    setattr(section, name, _coerce(getattr(section, name), value, key))


def parse_set_args(items: list[str] | None) -> dict[str, str]:
    """``["train.lr=1e-3", ...]`` (the CLI's ``--set``) -> ``{"train.lr": "1e-3"}``."""
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise BevbenchError(f"--set expects key=value, got {item!r}", field="--set")
        out[key.strip()] = value.strip()
    return out


def _route_tokens(spec: str, field: str):
    """Yield (town, token) of a route list spec (``;`` or ``,`` separate items; ``Town:`` sets the town)."""
    town = None
    for token in [t.strip() for t in spec.replace(";", ",").split(",") if t.strip()]:
        if ":" in token:
            town, token = token.split(":", 1)
            town, token = town.strip(), token.strip()
        if town is None:
            raise BevbenchError(f"route list {spec!r}: {token!r} has no town (expected Town:ids)", field=field)
        yield town, token


def _route_ids(spec: str, token: str, field: str) -> list[int]:
    try:
        if "-" in token:
            a, b = token.split("-", 1)
            return list(range(int(a), int(b) + 1))
        return [int(token)]
    except ValueError as exc:
        raise BevbenchError(f"route list {spec!r}: bad route id {token!r} (ids, ranges a-b or 'all')", field=field) from exc


def parse_route_list(spec: str, available: dict[str, list[int]] | None = None, field: str = "routes") -> list[tuple[str, int]]:
    """``"Town01:01-09,Town02:00"`` -> ``[("Town01", 1), ..., ("Town02", 0)]``. ``;`` or ``,`` separate towns.
    ``Town02:all`` is every route of that town in ``available`` (town -> route ids), in id order."""
    out: list[tuple[str, int]] = []
    for town, token in _route_tokens(spec, field):
        if token.lower() == "all":
            if available is None or town not in available:
                raise BevbenchError(f"route list {spec!r}: {town}:all needs the town's routes (none known here)", field=field)
            out.extend((town, i) for i in sorted(set(available[town])))
        else:
            out.extend((town, i) for i in _route_ids(spec, token, field))
    return out


def route_list_towns(spec: str, field: str = "routes") -> dict[str, list[int] | None]:
    """The towns a route list names and their route ids (None where it says ``all``)."""
    out: dict[str, list[int] | None] = {}
    for town, token in _route_tokens(spec, field):
        if token.lower() == "all" or out.get(town, []) is None:
            out[town] = None
        else:
            out.setdefault(town, []).extend(_route_ids(spec, token, field))
    return out
