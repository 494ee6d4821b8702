"""Moving traffic on a CARLA server: Traffic Manager vehicles and AI pedestrians for ``bevbench record``.

Two halves:

* pure planning (no simulator): how many actors a density asks for (:func:`traffic_counts`, from
  :func:`lane_km`), which spawn points (:func:`pick_spawn_points`, shuffled by the seed, none near the ego's
  starts), the pedestrians' speeds (:func:`walker_speeds`);
* :class:`CarlaTraffic`, the server calls, used only by :class:`bevbench.record.server.CarlaServer` (together
  they are the only code that talks to ``carla.Client``). It follows CARLA's traffic API: vehicles are spawned
  in one ``client.apply_batch_sync`` of ``SpawnActor(...).then(SetAutopilot(FutureActor, True, tm_port))`` and
  driven by the Traffic Manager (``client.get_trafficmanager(port)``) in synchronous mode with the recorder's
  world, a seeded random device and a global distance to the leading vehicle; pedestrians are
  ``walker.pedestrian.*`` bodies at ``world.get_random_location_from_navigation()`` (``set_pedestrians_seed``),
  each with one ``controller.ai.walker`` (a second batch, ``SpawnActor(controller, Transform(), walker_id)``),
  started after a tick and sent to a random navigation location at 1.0-1.6 m/s.

:meth:`CarlaTraffic.destroy` stops every controller and destroys every actor it spawned (one batch) and never
raises; the ids are registered as soon as each batch returns, so an error or Ctrl-C between batches leaves
nothing behind either.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from bevbench.errors import BevbenchError

#: The Traffic Manager's RPC port (CARLA's default; the config's ``record.tm_port``, ``bevbench record --tm-port``).
TM_PORT = 8000
#: Spawn points closer than this (metres) to a start of the ego are not used.
AVOID_RADIUS_M = 20.0
#: ``TrafficManager.set_global_distance_to_leading_vehicle`` (metres; CARLA's generate_traffic.py uses 2.5).
LEADING_DISTANCE_M = 2.5
#: Maximum walking speed of each pedestrian, drawn uniformly in this range (m/s).
WALKER_SPEED_MPS = (1.0, 1.6)
#: ``world.set_pedestrians_cross_factor``: the fraction of pedestrians that cross roads on their way.
CROSS_FACTOR = 0.1
#: Ticks after spawning, before the first frame: the vehicles pull away from their spawn points and the
#: pedestrians start walking (20 ticks = 1 s at the default 0.05 s time step).
WARMUP_TICKS = 20
#: Spacing of the lane samples (``carla.Map.generate_waypoints``) that measure the lane lengths (metres).
LANE_STEP_M = 2.0


@dataclass(frozen=True)
class TrafficPlan:
    """What to spawn: counts, the seed of every random choice, the Traffic Manager port, where not to spawn."""

    vehicles: int
    walkers: int
    seed: int
    tm_port: int = TM_PORT
    avoid_xy: tuple[tuple[float, float], ...] = ()  # world metres: the ego's starts
    avoid_radius_m: float = AVOID_RADIUS_M
    leading_distance_m: float = LEADING_DISTANCE_M
    walker_speed_mps: tuple[float, float] = WALKER_SPEED_MPS
    cross_factor: float = CROSS_FACTOR
    warmup_ticks: int = WARMUP_TICKS


@dataclass(frozen=True)
class TrafficCount:
    """What was spawned (may be fewer than planned: too few spawn points, a spawn collision, no navigation)."""

    vehicles: int = 0
    walkers: int = 0


# ============================================================================================ planning (pure)
def traffic_counts(driving_km: float, sidewalk_km: float, vehicles_per_km: float, pedestrians_per_km: float) -> tuple[int, int]:
    """(vehicles, pedestrians) = density x km, rounded: ``generate.vehicles_per_km`` per km of driving lane,
    ``generate.pedestrians_per_km`` per km of sidewalk (the generator's definitions). Negative or non-finite
    densities are a :class:`BevbenchError` naming the key."""
    for key, value in (("generate.vehicles_per_km", vehicles_per_km), ("generate.pedestrians_per_km", pedestrians_per_km)):
        if not (np.isfinite(value) and value >= 0):
            raise BevbenchError(f"must be a number >= 0, got {value!r}", field=key)
    return int(round(float(vehicles_per_km) * driving_km)), int(round(float(pedestrians_per_km) * sidewalk_km))


def pick_spawn_points(points_xy: np.ndarray, n: int, seed: int, avoid_xy: Sequence[tuple[float, float]] = (), radius_m: float = AVOID_RADIUS_M) -> list[int]:
    """Indices of ``n`` spawn points (``points_xy`` [N,2] world metres), in an order shuffled by ``seed``,
    none within ``radius_m`` of a point of ``avoid_xy``; fewer when fewer are left."""
    pts = np.asarray(points_xy, np.float64).reshape(-1, 2)  # [N,2]
    ok = np.ones(len(pts), bool)
    if len(avoid_xy) and len(pts):
        avoid = np.asarray(avoid_xy, np.float64).reshape(-1, 2)  # [M,2]
        d = np.linalg.norm(pts[:, None, :] - avoid[None, :, :], axis=-1)  # [N,M]
        ok = d.min(axis=1) >= radius_m
    order = np.random.default_rng([int(seed) & 0xFFFFFFFF, 1]).permutation(len(pts))  # [N]
    return [int(i) for i in order if ok[i]][: max(int(n), 0)]


def walker_speeds(n: int, seed: int, speed_mps: tuple[float, float] = WALKER_SPEED_MPS) -> np.ndarray:
    """[n] maximum walking speeds (m/s), uniform in ``speed_mps``, from ``seed``."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, 3]).uniform(speed_mps[0], speed_mps[1], int(n))


def lane_km(carla_map: Any, lane_type: Any, step_m: float = LANE_STEP_M) -> tuple[float, float]:
    """(km of driving lane, km of sidewalk) of a ``carla.Map``: ``generate_waypoints(step_m)`` on the driving
    lanes, ``step_m`` each; a driving sample whose lanes to the right (``get_right_lane()``: away from the
    road centre in CARLA's lane orientation, across shoulders and curbs) reach a sidewalk before another driving
    lane adds ``step_m`` of sidewalk, so each side's sidewalk counts once, beside its outermost driving lane.
    ``lane_type`` is ``carla.LaneType``."""
    drive = [w for w in carla_map.generate_waypoints(float(step_m)) if w.lane_type == lane_type.Driving]
    side = 0
    for w in drive:
        r = w.get_right_lane()
        for _ in range(6):  # shoulder, curb, border, parking ... then the sidewalk
            if r is None or r.lane_type == lane_type.Driving:
                break
            if r.lane_type == lane_type.Sidewalk:
                side += 1
                break
            r = r.get_right_lane()
    return len(drive) * step_m / 1000.0, side * step_m / 1000.0


def traffic_settings(cfg: Any) -> dict[str, Any] | None:
    """The recording's traffic from the config (``generate.vehicles_per_km``, ``generate.pedestrians_per_km``,
    ``generate.seed``) as a JSON-able dict for the progress fingerprint and the manifest; None when both
    densities are 0 (no traffic: the recorder behaves exactly as without this module)."""
    v, p = float(cfg.generate.vehicles_per_km), float(cfg.generate.pedestrians_per_km)
    traffic_counts(0.0, 0.0, v, p)  # validates both densities
    if v == 0 and p == 0:
        return None
    return {"vehicles_per_km": v, "pedestrians_per_km": p, "seed": int(cfg.generate.seed)}


def plan_traffic(settings: dict[str, Any], driving_km: float, sidewalk_km: float, starts_xy: Sequence[tuple[float, float]], tm_port: int = TM_PORT) -> TrafficPlan:
    """The :class:`TrafficPlan` of :func:`traffic_settings` on a map with these lane lengths (km), avoiding the
    ego's starts (world metres)."""
    n_vehicles, n_walkers = traffic_counts(driving_km, sidewalk_km, settings["vehicles_per_km"], settings["pedestrians_per_km"])
    return TrafficPlan(n_vehicles, n_walkers, int(settings["seed"]), int(tm_port), tuple((float(x), float(y)) for x, y in starts_xy))


# ============================================================================================ server calls
@dataclass
class CarlaTraffic:
    """The Traffic Manager vehicles and AI pedestrians of one recording on ``client`` / ``world``.

    ``carla`` is the ``carla`` module, ``call(what, fn, *args)`` runs one client call with the server's error
    mapping (:meth:`CarlaServer._call`), ``tick()`` advances the synchronous world one step.
    """

    carla: Any
    client: Any
    world: Any
    call: Callable[..., Any]
    tick: Callable[[], int]
    vehicle_ids: list[int] = field(default_factory=list)
    walker_ids: list[int] = field(default_factory=list)
    controller_ids: list[int] = field(default_factory=list)
    controllers: list[Any] = field(default_factory=list)
    tm: Any = None

    def spawn(self, plan: TrafficPlan) -> TrafficCount:
        """Spawn ``plan``'s vehicles and pedestrians, start them, run the warm-up ticks. Returns the counts."""
        lib = self.call("get_blueprint_library", self.world.get_blueprint_library)
        if plan.vehicles > 0:
            self._vehicles(plan, lib)
        if plan.walkers > 0:
            self._walkers(plan, lib)
        for _ in range(int(plan.warmup_ticks)):
            self.tick()
        count = TrafficCount(len(self.vehicle_ids), len(self.walker_ids))
        if count.vehicles < plan.vehicles or count.walkers < plan.walkers:
            warnings.warn(f"spawned {count.vehicles} of {plan.vehicles} vehicles and {count.walkers} of {plan.walkers} "
                          f"pedestrians (spawn points, collisions or navigation ran out)", stacklevel=2)
        return count

    def _batch(self, what: str, commands: list, do_tick: bool = True) -> list[int | None]:
        """``apply_batch_sync`` -> the new actor id per command (None where that command failed)."""
        responses = self.call(what, self.client.apply_batch_sync, commands, do_tick)
        return [None if r.error else int(r.actor_id) for r in responses]

    def _vehicles(self, plan: TrafficPlan, lib) -> None:
        cmd = self.carla.command
        self.tm = self.call(f"get_trafficmanager({plan.tm_port})", self.client.get_trafficmanager, int(plan.tm_port))
        self.call("traffic manager set_synchronous_mode", self.tm.set_synchronous_mode, True)  # as the recorder's world
        self.call("traffic manager set_random_device_seed", self.tm.set_random_device_seed, int(plan.seed))
        self.call("traffic manager set_global_distance_to_leading_vehicle", self.tm.set_global_distance_to_leading_vehicle, float(plan.leading_distance_m))
        bps = sorted((bp for bp in lib.filter("vehicle.*")
                      if bp.has_attribute("number_of_wheels") and bp.get_attribute("number_of_wheels").as_int() == 4), key=lambda b: b.id)
        if not bps:
            raise BevbenchError("the server has no 4-wheel vehicle blueprints", field="generate.vehicles_per_km")
        points = self.call("get_spawn_points", lambda: self.world.get_map().get_spawn_points())
        xy = np.array([[p.location.x, p.location.y] for p in points], np.float64).reshape(-1, 2)  # [N,2]
        chosen = pick_spawn_points(xy, plan.vehicles, plan.seed, plan.avoid_xy, plan.avoid_radius_m)
        rng = np.random.default_rng([int(plan.seed) & 0xFFFFFFFF, 2])
        batch = []
        for i in chosen:
            bp = bps[int(rng.integers(len(bps)))]
            if bp.has_attribute("color"):
                colors = list(bp.get_attribute("color").recommended_values)
                if colors:
                    bp.set_attribute("color", colors[int(rng.integers(len(colors)))])
            bp.set_attribute("role_name", "autopilot")
            batch.append(cmd.SpawnActor(bp, points[i]).then(cmd.SetAutopilot(cmd.FutureActor, True, int(plan.tm_port))))
        self.vehicle_ids += [i for i in self._batch("spawn vehicles (apply_batch_sync)", batch) if i is not None]

    def _walkers(self, plan: TrafficPlan, lib) -> None:
        c, cmd = self.carla, self.carla.command
        self.call("set_pedestrians_seed", self.world.set_pedestrians_seed, int(plan.seed) & 0xFFFFFFFF)
        self.call("set_pedestrians_cross_factor", self.world.set_pedestrians_cross_factor, float(plan.cross_factor))
        bps = sorted(lib.filter("walker.pedestrian.*"), key=lambda b: b.id)
        if not bps:
            raise BevbenchError("the server has no walker.pedestrian.* blueprints", field="generate.pedestrians_per_km")
        locations = [self.call("get_random_location_from_navigation", self.world.get_random_location_from_navigation) for _ in range(plan.walkers)]
        locations = [loc for loc in locations if loc is not None]
        if not locations:
            raise BevbenchError(
                "the server's map has no pedestrian navigation (get_random_location_from_navigation found nothing); "
                "record without pedestrians (--pedestrians-per-km 0) or on a map with a navigation mesh",
                field="generate.pedestrians_per_km")
        rng = np.random.default_rng([int(plan.seed) & 0xFFFFFFFF, 4])
        batch = []
        for loc in locations:
            bp = bps[int(rng.integers(len(bps)))]
            if bp.has_attribute("is_invincible"):
                bp.set_attribute("is_invincible", "false")
            batch.append(cmd.SpawnActor(bp, c.Transform(loc)))
        walkers = [i for i in self._batch("spawn pedestrians (apply_batch_sync)", batch) if i is not None]
        self.walker_ids += walkers
        ctl_bp = lib.find("controller.ai.walker")
        ctl = self._batch("spawn walker controllers (apply_batch_sync)", [cmd.SpawnActor(ctl_bp, c.Transform(), w) for w in walkers])
        self.controller_ids += [i for i in ctl if i is not None]
        lonely = [w for w, i in zip(walkers, ctl) if i is None]
        if lonely:  # a pedestrian without a controller would stand still: not spawned after all
            self._destroy_ids(lonely)
            self.walker_ids = [w for w in self.walker_ids if w not in lonely]
        self.tick()  # the client sees the new walkers' transforms before their controllers start
        self.controllers = list(self.call("get_actors(controllers)", self.world.get_actors, list(self.controller_ids)))
        speeds = walker_speeds(len(self.controllers), plan.seed, plan.walker_speed_mps)
        for controller, speed in zip(self.controllers, speeds):
            self.call("walker controller start", controller.start)
            target = self.call("get_random_location_from_navigation", self.world.get_random_location_from_navigation)
            if target is not None:  # none found this time: no target set
                self.call("walker controller go_to_location", controller.go_to_location, target)
            self.call("walker controller set_max_speed", controller.set_max_speed, float(speed))

    def _destroy_ids(self, ids: list[int]) -> None:
        if not ids:
            return
        try:
            self.client.apply_batch_sync([self.carla.command.DestroyActor(i) for i in ids], False)
        except RuntimeError:
            pass  # the server is gone: its actors went with it

    def destroy(self) -> None:
        """Stop every controller, destroy every vehicle, pedestrian and controller spawned, release the Traffic
        Manager's synchronous mode. Never raises; safe to call twice."""
        for controller in self.controllers:
            try:
                controller.stop()
            except RuntimeError:
                pass
        self._destroy_ids(self.vehicle_ids + self.controller_ids + self.walker_ids)
        self.vehicle_ids, self.walker_ids, self.controller_ids, self.controllers = [], [], [], []
        if self.tm is not None:
            try:
                self.tm.set_synchronous_mode(False)  # before the world goes back to asynchronous mode
            except RuntimeError:
                pass
            self.tm = None
