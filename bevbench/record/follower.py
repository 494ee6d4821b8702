"""Route following for the recorder's drive mode: projection of the ego on its route, pure pursuit + PID.

:class:`RouteFollower` turns the ego's pose and speed into a ``VehicleControl`` (throttle, steer, brake);
:func:`project_on_route` says how far along (and how far off) the route the ego is. Pure: no server.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from bevbench.config import Config
from bevbench.geometry import world_to_ego_xy
from bevbench.record.world import TownLayer


def project_on_route(route, xy: tuple[float, float], s_hint: float, window_m: float = 15.0) -> tuple[float, float]:
    """Project a world point (metres) onto the dense route near ``s_hint``: (s along the route, signed lateral
    offset in metres, positive = right of the direction of travel).

    Only the dense segments within ``window_m`` of ``s_hint`` are searched, so a route that crosses itself is
    followed, not jumped.
    """
    s, pts = route.s, route.xy
    lo = max(int(np.searchsorted(s, s_hint - window_m)) - 1, 0)
    hi = min(int(np.searchsorted(s, s_hint + window_m)) + 1, len(s) - 1)
    if hi <= lo:
        return float(s[lo]), 0.0
    a, b = pts[lo:hi], pts[lo + 1 : hi + 1]  # [M,2] segment starts / ends
    d = b - a
    L2 = np.maximum((d**2).sum(-1), 1e-12)
    p = np.asarray(xy, dtype=np.float64)
    t = np.clip(((p - a) * d).sum(-1) / L2, 0.0, 1.0)  # [M]
    foot = a + t[:, None] * d
    dist = np.linalg.norm(foot - p, axis=-1)
    i = int(np.argmin(dist))
    s_proj = float(s[lo + i] + t[i] * (s[lo + i + 1] - s[lo + i]))
    cross = d[i, 0] * (p[1] - a[i, 1]) - d[i, 1] * (p[0] - a[i, 0])  # > 0: right of travel (y right, left-handed)
    return s_proj, float(math.copysign(dist[i], cross) if cross else 0.0)


@dataclass
class ControllerState:
    """The follower's memory: speed-error integral (m) and last error (m/s)."""

    integral: float = 0.0
    last_error: float = 0.0


@dataclass
class RouteFollower:
    """Lateral pure pursuit + longitudinal PID on ``VehicleControl`` (CARLA: steer > 0 turns right).

    Steering: the look-ahead point ``lookahead_m`` ahead along the route, at angle ``alpha`` from the heading
    (ego frame); front-wheel angle ``atan(2 L sin(alpha) / l_d)`` with wheelbase ``L``, normalised by
    ``max_steer_deg``. Speed: PID on ``target_speed - speed`` (m/s), positive output is throttle, negative
    brake; ``turn_speed_mps`` on turn and junction segments.
    """

    target_speed_mps: float
    turn_speed_mps: float
    lookahead_m: float
    wheelbase_m: float
    max_steer_deg: float
    kp: float
    ki: float
    kd: float
    dt: float
    frame_pose: Callable  # (route, s_m) -> pose dict (bevbench.towns.frame_pose)
    segment_at: Callable  # (route, s_m) -> segment label
    state: ControllerState = field(default_factory=ControllerState)

    @classmethod
    def from_config(cls, cfg: Config, layer: "TownLayer") -> "RouteFollower":
        r = cfg.record
        return cls(r.target_speed_mps, r.turn_speed_mps, r.lookahead_m, r.wheelbase_m, r.max_steer_deg, r.kp, r.ki, r.kd, r.fixed_delta_s, layer.frame_pose, layer.segment_at)

    def step(self, route, pose: dict[str, float], speed: float, s_m: float, noise: tuple[float, float] | None = None) -> tuple[float, float, float]:
        """One control step -> (throttle [0,1], steer [-1,1], brake [0,1]) for the ego at ``pose`` / ``speed`` (m/s)
        whose projection on the route is ``s_m`` metres. ``noise`` = (steering offset, throttle offset) of the
        study's noisers (:mod:`bevbench.record.noise`): added to the steer and to the longitudinal command
        before clipping, as the generator's driver does."""
        u, steer = self.command(route, pose, speed, s_m)
        if noise is not None:
            steer, u = steer + noise[0], u + noise[1]
        return to_control(u, steer)

    def command(self, route, pose: dict[str, float], speed: float, s_m: float) -> tuple[float, float]:
        """The follower's own command before clipping -> (longitudinal ``u``: > 0 throttle, < 0 brake; steer);
        advances the PID state."""
        look = self.frame_pose(route, min(s_m + self.lookahead_m, route.length_m))
        tx, ty = world_to_ego_xy(np.array([[look["x"], look["y"]]]), pose["x"], pose["y"], pose["yaw"])[0]
        ld = max(math.hypot(tx, ty), 1e-3)
        alpha = math.atan2(ty, tx)
        wheel = math.atan2(2.0 * self.wheelbase_m * math.sin(alpha), ld)  # radians, > 0 right
        steer = math.degrees(wheel) / self.max_steer_deg
        target = self.turn_speed_mps if self.segment_at(route, s_m) != "straight" else self.target_speed_mps
        error = target - speed
        self.state.integral = float(np.clip(self.state.integral + error * self.dt, -10.0, 10.0))
        deriv = (error - self.state.last_error) / self.dt
        self.state.last_error = error
        u = self.kp * error + self.ki * self.state.integral + self.kd * deriv
        return float(u), float(steer)


def to_control(u: float, steer: float) -> tuple[float, float, float]:
    """Longitudinal command ``u`` and steer -> ``VehicleControl`` (throttle [0,1], steer [-1,1], brake [0,1]):
    both clipped to [-1, 1], positive ``u`` is throttle, negative brake."""
    u = float(np.clip(u, -1.0, 1.0))
    return float(np.clip(u, 0.0, 1.0)), float(np.clip(steer, -1.0, 1.0)), float(np.clip(-u, 0.0, 1.0))
