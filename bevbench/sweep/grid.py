"""The sweep's grid: ``cfg.sweep.grid`` expanded into named entries, the children in run order (entry x seed),
each child's full config, and the test splits of ``cfg.sweep.evaluate``."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bevbench.config import CAMERA_LAYOUTS, Config, apply_overrides
from bevbench.errors import BevbenchError

#: Grid-entry shorthands -> dotted config keys.
SHORTHANDS = {"model": "model.name", "cameras": "loader.cameras", "loss": "train.loss"}


@dataclass(frozen=True)
class GridEntry:
    """One grid entry resolved: run name and its dotted overrides (shorthands expanded)."""

    name: str
    overrides: dict[str, Any]


@dataclass(frozen=True)
class Child:
    """One child run of the sweep: a grid entry at one seed."""

    entry: GridEntry
    seed: int

    @property
    def name(self) -> str:
        return self.entry.name

    @property
    def key(self) -> str:
        """``name/seed=S``: the child's identity inside its sweep (tag ``bevbench.sweep.child``)."""
        return f"{self.entry.name}/seed={self.seed}"


def entry_name(overrides: dict[str, Any], cfg: Config | None = None) -> str:
    """Default run name of an entry: ``{model}-{loss}-{n}cam`` (DESIGN.md), e.g. ``cvt-l1-4cam``; what the entry
    does not set comes from ``cfg`` (the sweep's config; else the defaults)."""
    base = cfg if cfg is not None else Config()
    names = overrides.get("loader.camera_names") or base.loader.camera_names
    n = len(names) if names else overrides.get("loader.cameras", base.loader.cameras)
    return f"{overrides.get('model.name', base.model.name)}-{overrides.get('train.loss', base.train.loss)}-{n}cam"


def expand_grid(cfg: Config) -> list[GridEntry]:
    """``cfg.sweep.grid`` -> validated :class:`GridEntry` list (unique names, known keys, known layouts)."""
    grid = cfg.sweep.grid
    if not isinstance(grid, list) or not grid:
        raise BevbenchError("the grid must be a non-empty list of entries", field="sweep.grid")
    entries: list[GridEntry] = []
    for i, raw in enumerate(grid):
        where = f"sweep.grid[{i}]"
        if not isinstance(raw, dict):
            raise BevbenchError(f"entry must be a dict, got {type(raw).__name__}", field=where)
        overrides: dict[str, Any] = {}
        name = None
        for key, value in raw.items():
            if key == "name":
                name = str(value)
            elif key in SHORTHANDS:
                overrides[SHORTHANDS[key]] = value
            elif "." in key:
                overrides[key] = value
            else:
                valid = ", ".join(["name", *SHORTHANDS, "<section>.<key>"])
                raise BevbenchError(f"unknown entry key {key!r}; valid: {valid}", field=f"{where}.{key}")
        try:
            child_cfg = apply_overrides(cfg, overrides)
        except BevbenchError as exc:
            raise BevbenchError(f"bad override ({exc})", field=where) from exc
        if not child_cfg.loader.camera_names and child_cfg.loader.cameras not in CAMERA_LAYOUTS:
            raise BevbenchError(
                f"cameras={child_cfg.loader.cameras!r}; valid: {sorted(CAMERA_LAYOUTS)} (or set loader.camera_names)",
                field=f"{where}.cameras",
            )
        name = name or entry_name(overrides, cfg)
        if not name or "/" in name:
            raise BevbenchError(f"bad run name {name!r} (non-empty, no '/')", field=f"{where}.name")
        if any(e.name == name for e in entries):
            raise BevbenchError(f"duplicate run name {name!r}; give the entry a distinct 'name'", field=f"{where}.name")
        entries.append(GridEntry(name, overrides))
    return entries


def plan_children(cfg: Config, only: list[str] | None = None) -> list[Child]:
    """Children in run order (seed-major: the whole grid at seed 0, then seed 1, ...), restricted to ``only``."""
    entries = expand_grid(cfg)
    names = [e.name for e in entries]
    for name in only or []:
        if name not in names:
            raise BevbenchError(f"unknown run name {name!r}; valid: {', '.join(names)}", field="--only")
    seeds = cfg.sweep.seeds
    if not isinstance(seeds, list) or not seeds or len(set(seeds)) != len(seeds):
        raise BevbenchError(f"seeds must be a non-empty list of distinct integers, got {seeds!r}", field="sweep.seeds")
    selected = [e for e in entries if not only or e.name in only]
    return [Child(e, int(s)) for s in seeds for e in selected]


def eval_splits(cfg: Config) -> list[tuple[str, str]]:
    """``cfg.sweep.evaluate`` -> ``[(split name, route spec or town), ...]`` (``@val``/``@test`` resolved)."""
    out: list[tuple[str, str]] = []
    for i, item in enumerate(cfg.sweep.evaluate):
        name, sep, spec = str(item).partition("=")
        name, spec = name.strip(), spec.strip()
        if not sep or not name or not spec or "/" in name:
            raise BevbenchError(f"expected NAME=SPEC (e.g. Town02=Town02), got {item!r}", field=f"sweep.evaluate[{i}]")
        if spec.startswith("@"):
            attr = spec[1:]
            if attr not in ("train", "val", "test"):
                raise BevbenchError(f"{spec!r}: valid references are @train, @val, @test", field=f"sweep.evaluate[{i}]")
            spec = getattr(cfg.loader, attr)
        if any(n == name for n, _ in out):
            raise BevbenchError(f"duplicate split name {name!r}", field=f"sweep.evaluate[{i}]")
        out.append((name, spec))
    return out


def child_config(cfg: Config, child: Child, sweep_dir: Path, tracking_uri: str) -> Config:
    """The full config of one child: sweep config + entry overrides + seed + its checkpoint folder."""
    ccfg = apply_overrides(cfg, child.entry.overrides)
    ccfg.train.seed = child.seed
    ccfg.train.runs_dir = str(sweep_dir / f"seed-{child.seed}")
    ccfg.train.tracking_uri = tracking_uri
    return ccfg

