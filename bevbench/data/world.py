"""The generator's world: towns, routes, driven routes, renderers and BEV targets of every town the splits
name, built once in the parent and handed to the render workers as one pickle (:mod:`bevbench.data.generate`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bevbench.config import Config, route_list_towns
from bevbench.data.frames import drive_for
from bevbench.data.plan import SPLITS
from bevbench.errors import BevbenchError


@dataclass
class World:
    """Towns, routes and per-town renderer / BEV targets (built once in the parent, shared with workers)."""

    cfg: Config
    towns: dict[str, Any] = field(default_factory=dict)
    routes: dict[tuple[str, int], Any] = field(default_factory=dict)
    renderers: dict[str, Any] = field(default_factory=dict)
    targets: dict[str, Any] = field(default_factory=dict)
    #: per (town, route): parked vehicles hidden on that route because they would block it (bool per scene object)
    hidden: dict[tuple[str, int], Any] = field(default_factory=dict)
    #: per (town, route): the driven route (generate.driver=study; None on rails)
    drives: dict[tuple[str, int], Any] = field(default_factory=dict)
    #: per (town, route): the frame states of the plan (bevbench.data.frames.frame_states), set before rendering
    states: dict[tuple[str, int], dict[str, np.ndarray]] = field(default_factory=dict)
    #: per (town, route): the traffic's lane graph (corridor, lanes shifted past the parked cars kept); traffic on only
    traffic_graphs: dict[tuple[str, int], Any] = field(default_factory=dict)


def routes_file_list(routes_file) -> list[Path]:
    """``--routes`` as a list of paths (None, one path, or several)."""
    if routes_file is None:
        return []
    items = [routes_file] if isinstance(routes_file, (str, Path)) else list(routes_file)
    return [Path(p) for p in items]


def build_world(cfg: Config, *, xodr_dir: str | Path | None = None, routes_file=None,
                texture_cache: str | Path | None = "default", log=None) -> World:
    """Load the towns and routes the splits name, drive each route (``generate.driver``), and build a renderer
    and BEV targets per town. ``routes_file``: None (embedded routes), one leaderboard XML or several."""
    from bevbench.geometry import BevGrid
    from bevbench.render.conditions import parse_force_weather
    from bevbench.render.materials import default_cache_dir
    from bevbench.render.renderer import Renderer
    from bevbench.render.rig import build_rig
    from bevbench.towns import BevTargets, load_routes, load_town

    parse_force_weather(cfg.generate.force_weather)  # a bad assignment fails here, before any worker starts
    if texture_cache == "default":
        texture_cache = default_cache_dir()
    files = routes_file_list(routes_file)
    for f in files:
        if not f.is_file():
            raise BevbenchError("routes file not found", path=f, field="--routes")
    if xodr_dir is not None and not Path(xodr_dir).is_dir():
        raise BevbenchError("not a folder", path=xodr_dir, field="--xodr-dir")
    rig = build_rig(cfg.rig, source="config rig")
    bev = cfg.bev
    grid = BevGrid(bev.height, bev.width, bev.resolution, bev.ego_offset_px)
    world = World(cfg)
    by_town: dict[str, list[int] | None] = {}  # None: every route of the town
    for split in SPLITS:
        for town, ids in route_list_towns(getattr(cfg.generate, split), field=f"generate.{split}").items():
            if ids is None or by_town.get(town, []) is None:
                by_town[town] = None
            else:
                by_town.setdefault(town, []).extend(ids)
    for name, ids in by_town.items():
        t0 = time.perf_counter()
        xodr = None
        if xodr_dir is not None:
            xodr = Path(xodr_dir) / f"{name}.xodr"
            if not xodr.is_file():
                raise BevbenchError(f"no OpenDRIVE file for town {name!r}", path=xodr, field="--xodr-dir")
        town = load_town(name, xodr=xodr, cfg=cfg.town)
        for route in load_routes(town, files or None, None if ids is None else sorted(set(ids))):
            world.routes[(name, int(route.route_id))] = route
            world.drives[(name, int(route.route_id))] = drive_for(cfg, route)
        town.carla_map = None  # not picklable and not needed past routing
        world.towns[name] = town
        renderer = Renderer(town, rig, parked_vehicles=cfg.generate.parked_vehicles, texture_cache=texture_cache)
        world.renderers[name] = renderer
        for (tname, rid), route in world.routes.items():
            if tname == name:  # decided once per route: no parked car within ROUTE_CLEARANCE_M of its dense path
                world.hidden[(tname, rid)] = renderer.route_hidden(route.xy)
                if float(cfg.generate.vehicles_per_km) > 0:
                    _plan_traffic(world, renderer, town, (tname, rid), route)
        world.targets[name] = BevTargets(town, grid, bev)
        if log:
            n_hidden = sum(int(m.sum()) for (tn, _), m in world.hidden.items() if tn == name)
            n_routes = sum(1 for tn, _ in world.routes if tn == name)
            log(f"{name}: {n_routes} routes ({cfg.generate.driver} driver), {len(town.scene)} scene objects ({n_hidden} parked-vehicle placements hidden "
                f"on the routes they would block), ready in {time.perf_counter() - t0:.1f} s")
    return world


def _plan_traffic(world: World, renderer, town, key: tuple[str, int], route) -> None:
    """The route's traffic lane graph; the parked vehicles moving traffic cannot pass are hidden on that route
    too (the others stay: the lanes are shifted past them, :func:`bevbench.towns.lane_graph.parked_offsets`)."""
    from bevbench.towns.traffic import TrafficParams, traffic_graph

    hidden = world.hidden[key]
    idx = [i for i, o in enumerate(renderer.scene) if o.kind == "vehicle" and not hidden[i]] if renderer.parked_vehicles else []
    parked = [np.asarray(renderer.scene[i].footprint, np.float64).reshape(-1, 2) for i in idx]
    graph, hide = traffic_graph(town, route.xy, TrafficParams.from_config(world.cfg.generate), parked)
    if len(idx):
        hidden = hidden.copy()
        hidden[np.asarray(idx)[hide]] = True
        world.hidden[key] = hidden
    world.traffic_graphs[key] = graph
