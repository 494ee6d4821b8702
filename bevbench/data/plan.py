"""The generator's frame plan: which routes each split has (``generate.train`` / ``val`` / ``test``) and how many
frames each route gets (in proportion to its length, largest remainder; :mod:`bevbench.data.generate`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from bevbench.config import Config, parse_route_list
from bevbench.errors import BevbenchError

SPLITS = ("train", "val", "test")


def allocate_frames(lengths: list[float], total: int, cap: int = 0) -> list[int]:
    """Split ``total`` frames over routes in proportion to their ``lengths`` (metres), exactly, by largest
    remainder (ties to the earlier route); ``cap`` > 0 limits each route (the total is then smaller)."""
    if total < 0:
        raise BevbenchError(f"frame count must be >= 0, got {total}", field="generate.frames")
    lengths = [float(x) for x in lengths]
    if not lengths:
        return []
    if any(not (x > 0) for x in lengths):
        raise BevbenchError("every route needs a positive length", field="routes")
    tot = sum(lengths)
    exact = [total * x / tot for x in lengths]
    counts = [int(math.floor(e)) for e in exact]
    rest = total - sum(counts)
    order = sorted(range(len(lengths)), key=lambda i: (-(exact[i] - counts[i]), i))
    for i in order[:rest]:
        counts[i] += 1
    if cap > 0:
        counts = [min(c, cap) for c in counts]
    return counts


@dataclass
class RoutePlan:
    """One route of the dataset: its split, how many frames, at which spacing (metres)."""

    split: str
    town: str
    route_id: int
    length_m: float
    frames: int

    @property
    def spacing_m(self) -> float:
        return self.length_m / self.frames if self.frames else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"town": self.town, "route": self.route_id, "length_m": round(self.length_m, 3), "frames": self.frames,
                "spacing_m": round(self.spacing_m, 4)}


def split_routes(cfg: Config, available: dict[str, list[int]] | None = None) -> dict[str, list[tuple[str, int]]]:
    """``{split: [(town, route id), ...]}`` from ``generate.train/val/test``; a route in two splits is an error.
    ``available`` (town -> route ids) expands ``Town:all``."""
    out: dict[str, list[tuple[str, int]]] = {}
    seen: dict[tuple[str, int], str] = {}
    for split in SPLITS:
        spec = getattr(cfg.generate, split)
        routes = parse_route_list(spec, available, field=f"generate.{split}") if spec.strip() else []
        for key in routes:
            if key in seen:
                raise BevbenchError(f"{key[0]} route {key[1]:02d} is in both {seen[key]} and {split}", field=f"generate.{split}")
            seen[key] = split
        out[split] = routes
    return out


def plan_dataset(cfg: Config, routes: dict[tuple[str, int], Any]) -> list[RoutePlan]:
    """The frame plan of every split (see module docstring). ``routes`` maps (town, id) -> Route."""
    plans: list[RoutePlan] = []
    available: dict[str, list[int]] = {}
    for town, rid in routes:
        available.setdefault(town, []).append(int(rid))
    for split, keys in split_routes(cfg, available).items():
        if not keys:
            continue
        total = int(getattr(cfg.generate, f"frames_{split}"))
        lengths = [routes[k].length_m for k in keys]
        counts = allocate_frames(lengths, total, int(cfg.generate.max_frames_per_route))
        plans.extend(RoutePlan(split, t, i, float(L), int(n)) for (t, i), L, n in zip(keys, lengths, counts))
    return plans
