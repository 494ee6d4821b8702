"""Where each frame of a route is: the ego pose per frame under ``generate.driver`` and its statistics.

* ``study`` (default) -- the route is driven once (:func:`bevbench.towns.driver.drive_route`: kinematic
  bicycle, pure pursuit at 6 m/s slowing in turns, the study's throttle and steering noisers, seeded by
  ``(generate.seed, town, route)``) and its ``n`` frames are spread uniformly in driving time,
  ``t_k = (k + 0.5) * T / n`` (the study's frames are 10 Hz simulator ticks, so spacing follows speed; our
  frame count per route is fixed by the plan, so the effective frame rate is ``n / T``). The pose is the
  driven vehicle's (off the lane centre, with a heading error); ``s_m`` is its progress (projection on the
  route), which crops the route band and the trajectory.
* ``rails`` -- the ego on the lane centre at ``s_k = (k + 0.5) * L / n``, heading along the route (the
  behaviour before the driver; kept for ablation). ``t_s`` is then ``s / drive.speed_mps``.

A route's frame states are a pure function of the route, the config and the seed, so every worker and every
rerun computes the same poses.
"""
from __future__ import annotations

import zlib
from typing import Any

import numpy as np

from bevbench.errors import unknown_name

DRIVERS = ("study", "rails")


def frame_positions(length_m: float, n: int) -> np.ndarray:
    """Distances along a route (metres) of its ``n`` rails frames: ``(k + 0.5) * length / n``, [n]."""
    return (np.arange(n, dtype=np.float64) + 0.5) * (float(length_m) / max(n, 1))


def drive_seed(seed: int, town: str, route_id: int) -> list[int]:
    """Seed sequence of a route's driver noise (stable across processes and Python versions)."""
    return [zlib.crc32(f"driver:{town}".encode()), int(seed) & 0xFFFFFFFF, int(route_id)]


def traffic_seed(seed: int, town: str, route_id: int) -> list[int]:
    """Seed sequence of a route's traffic (like :func:`drive_seed`, its own stream)."""
    return [zlib.crc32(f"traffic:{town}".encode()), int(seed) & 0xFFFFFFFF, int(route_id)]


def dynamic_channels(cfg) -> list[str]:
    """The optional BEV channels after road, lane, route (``bev.channels[3:]``, e.g. vehicle, pedestrian)."""
    return list(cfg.bev.channels[3:])


def traffic_on(cfg) -> bool:
    return float(cfg.generate.vehicles_per_km) > 0 or float(cfg.generate.pedestrians_per_km) > 0


def traffic_meta(cfg) -> dict[str, Any] | None:
    """The manifest's ``traffic`` entry (densities, tick, the dynamic channels); None for the study's empty
    towns with three channels (so their manifests stay as they were)."""
    if not traffic_on(cfg) and not dynamic_channels(cfg):
        return None
    return {"vehicles_per_km": float(cfg.generate.vehicles_per_km), "pedestrians_per_km": float(cfg.generate.pedestrians_per_km),
            "tick_s": float(cfg.generate.tick_s), "channels": dynamic_channels(cfg), "simulated": traffic_on(cfg)}


def ego_track(cfg, route, drive=None) -> np.ndarray:
    """The ego's (t, x, y, yaw) rows [T,4] the traffic yields to: the driven ticks, or on rails the route at
    ``drive.speed_mps``."""
    if drive is not None:
        return np.stack([drive.col("t"), drive.col("x"), drive.col("y"), drive.col("yaw")], -1)
    t = np.asarray(route.s, np.float64) / max(float(cfg.drive.speed_mps), 1e-6)
    return np.stack([t, route.xy[:, 0], route.xy[:, 1], np.degrees(np.unwrap(np.radians(route.yaw)))], -1)


def route_traffic(cfg, town, route, states: dict[str, np.ndarray], drive=None, graph=None, stats: dict | None = None):
    """The moving actors at every frame of a route (:func:`bevbench.towns.traffic.simulate_traffic` at the frames'
    driving times ``states["t_s"]``), seeded by :func:`traffic_seed`; list of ActorFrame [n]."""
    from bevbench.towns.traffic import TrafficParams, simulate_traffic

    params = TrafficParams.from_config(cfg.generate)
    return simulate_traffic(town, ego_track(cfg, route, drive), params, traffic_seed(cfg.generate.seed, route.town, route.route_id),
                            states["t_s"], route_xy=route.xy, graph=graph, stats=stats)


def drive_for(cfg, route):
    """The driven route of ``generate.driver=study`` (None for ``rails``)."""
    driver = cfg.generate.driver
    if driver not in DRIVERS:
        raise unknown_name("generate.driver", driver, DRIVERS)
    if driver == "rails":
        return None
    from bevbench.towns.driver import DriverParams, drive_route

    return drive_route(route, DriverParams.from_config(cfg.drive, cfg.generate.tick_s), drive_seed(cfg.generate.seed, route.town, route.route_id))


def frame_states(cfg, route, n: int, drive=None) -> dict[str, np.ndarray]:
    """Per frame (arrays [n]): ``x, y, z, yaw`` (world, degrees), ``s_m``, ``t_s``, ``offset_m``,
    ``heading_err_deg``, ``speed_mps``. ``drive`` is :func:`drive_for`'s result (None: rails)."""
    if drive is None:
        s = frame_positions(route.length_m, n)
        yaw_u = np.degrees(np.unwrap(np.radians(route.yaw)))
        yaw = np.interp(s, route.s, yaw_u)
        return {"x": np.interp(s, route.s, route.xy[:, 0]), "y": np.interp(s, route.s, route.xy[:, 1]),
                "z": np.interp(s, route.s, route.z), "yaw": _wrap(yaw), "s_m": s,
                "t_s": s / max(float(cfg.drive.speed_mps), 1e-6), "offset_m": np.zeros(n), "heading_err_deg": np.zeros(n),
                "speed_mps": np.full(n, float(cfg.drive.speed_mps))}
    st = drive.at(drive.frame_times(n))
    s = np.clip(st["s"], 0.0, route.length_m)
    return {"x": st["x"], "y": st["y"], "z": np.interp(s, route.s, route.z), "yaw": _wrap(st["yaw"]), "s_m": s,
            "t_s": st["t"], "offset_m": st["offset"], "heading_err_deg": st["heading_err"], "speed_mps": st["speed"]}


def _wrap(yaw_deg: np.ndarray) -> np.ndarray:
    y = (np.asarray(yaw_deg, np.float64) + 180.0) % 360.0 - 180.0
    return np.where(y == -180.0, 180.0, y)


def index_frame(route, states: dict[str, np.ndarray]):
    """index.csv rows of a route (bevbench.data.format INDEX_COLUMNS + DRIVE_COLUMNS)."""
    import pandas as pd

    from bevbench.towns import segment_at

    n = len(states["s_m"])
    return pd.DataFrame({
        "frame": np.arange(n), "x": states["x"], "y": states["y"], "z": states["z"], "pitch": np.zeros(n), "yaw": states["yaw"],
        "roll": np.zeros(n), "s_m": states["s_m"], "segment": [segment_at(route, float(s)) for s in states["s_m"]],
        "t_s": states["t_s"], "offset_m": states["offset_m"], "heading_err_deg": states["heading_err_deg"], "speed_mps": states["speed_mps"],
    })


def split_drive_stats(plans, states: dict[tuple[str, int], dict[str, np.ndarray]]) -> dict[str, Any]:
    """Per split: lateral offset and heading error statistics of its frames (:func:`bevbench.towns.driver.drive_stats`)."""
    from bevbench.towns.driver import drive_stats

    out: dict[str, Any] = {}
    for split in dict.fromkeys(p.split for p in plans):
        keys = [(p.town, p.route_id) for p in plans if p.split == split and p.frames > 0]
        if not keys:
            continue
        off = np.concatenate([states[k]["offset_m"] for k in keys])
        head = np.concatenate([states[k]["heading_err_deg"] for k in keys])
        speed = np.concatenate([states[k]["speed_mps"] for k in keys])
        out[split] = drive_stats(off, head) | {"speed_mean_mps": round(float(speed.mean()), 3)}
    return out
