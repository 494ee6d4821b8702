"""The recorder's frame schedule: where along a route its frames lie, and the spacing per route.

A route of a ``cfg.generate`` split gets exactly the generator's frames (:func:`route_spacings`); any other route
gets ``record.spacing_m`` or ``--spacing``. Pure: no server, no files.
"""
from __future__ import annotations

import math

import numpy as np

from bevbench.config import Config, parse_route_list
from bevbench.data.generate import allocate_frames
from bevbench.errors import BevbenchError


def frame_positions(length_m: float, spacing_m: float) -> np.ndarray:
    """Distances along a route (metres) of its frames: ``(k + 0.5) * spacing`` for every such point < length.

    [N] float64. ``spacing_m`` must be positive; a route shorter than half a spacing gets no frame.
    """
    if not (spacing_m > 0 and math.isfinite(spacing_m)):
        raise BevbenchError(f"frame spacing must be a positive number of metres, got {spacing_m!r}", field="record.spacing_m")
    n = int(math.floor(length_m / spacing_m + 0.5)) if length_m > 0 else 0
    s = (np.arange(n, dtype=np.float64) + 0.5) * spacing_m
    return s[s < length_m]


def split_of(town: str, route_id: int, cfg: Config) -> str | None:
    """Which split (``train``/``val``/``test``) of ``cfg.generate`` lists ``town:route_id``; None if none does."""
    for split in ("train", "val", "test"):
        if (town, int(route_id)) in parse_route_list(getattr(cfg.generate, split)):
            return split
    return None


def route_spacings(routes: list, cfg: Config, spacing_m: float | None) -> dict[int, float]:
    """Frame spacing (metres) per route id.

    ``spacing_m`` (``--spacing``) wins. Otherwise a route of a split of ``cfg.generate`` gets exactly the
    generator's frames: the split's ``frames_<split>`` allocated over its routes by length
    (:func:`bevbench.data.generate.allocate_frames`), spacing ``length / frames``, so that
    :func:`frame_positions` gives the generator's positions ``(k + 0.5) * length / frames``; any other route
    gets ``cfg.record.spacing_m``.
    """

    if spacing_m is not None:
        return {r.route_id: float(spacing_m) for r in routes}
    out: dict[int, float] = {}
    by_split: dict[str, list] = {}
    for r in routes:
        split = split_of(r.town, r.route_id, cfg)
        if split is None:
            out[r.route_id] = float(cfg.record.spacing_m)
        else:
            by_split.setdefault(split, []).append(r)
    for split, members in by_split.items():
        order = {key: i for i, key in enumerate(parse_route_list(getattr(cfg.generate, split)))}
        members = sorted(members, key=lambda r: order[(r.town, r.route_id)])  # the generator's order (ties)
        frames = int(getattr(cfg.generate, f"frames_{split}"))
        counts = allocate_frames([r.length_m for r in members], frames, int(cfg.generate.max_frames_per_route))
        for r, n in zip(members, counts):
            out[r.route_id] = r.length_m / n if n > 0 else float(cfg.record.spacing_m)
    return out


def _split_routes(routes: list, town, job, layer, cfg: Config) -> list:
    """``routes`` plus the other routes of this town in the same ``cfg.generate`` splits (from the same routes
    file), so that recording a few routes of a split gives them the same spacing as recording all of them."""
    if job.spacing_m is not None:
        return routes
    have = {r.route_id for r in routes}
    want: set[int] = set()
    for r in routes:
        split = split_of(r.town, r.route_id, cfg)
        if split:
            want |= {i for t, i in parse_route_list(getattr(cfg.generate, split)) if t == r.town}
    extra_ids = sorted(want - have)
    if not extra_ids:
        return routes
    try:
        extra = layer.load_routes(town, job.routes_file, extra_ids)
    except BevbenchError as exc:
        raise BevbenchError(
            f"the routes file lacks routes {extra_ids} of the config's splits, needed for the generator's frame "
            f"spacing ({exc}); pass --spacing M or --set generate.train/val/test to match the file",
            path=job.routes_file or "embedded routes",
            field="route.id",
        ) from exc
    return list(routes) + list(extra)
