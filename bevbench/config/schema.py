"""The schema of :mod:`bevbench.config`: one dataclass per section (owned by the subsystem it configures) and
:class:`Config`, the full resolved config of a job (``to_dict`` / ``flat`` / ``to_json`` / ``from_dict``).

Add a field to a section with a default here and, where a preset differs, in ``PRESETS``
(:mod:`bevbench.config.presets`). A new section is a dataclass here plus one field of :class:`Config`.
"""
from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from bevbench.config.model import ModelConfig, load_model_section
from bevbench.config.parse import _set_field, validate_channels
from bevbench.config.presets import STUDY_GRID
from bevbench.errors import BevbenchError


@dataclass
class CameraConfig:
    """One camera of the rig: pose relative to the ego (CARLA: metres, degrees), horizontal FOV, image size."""

    name: str
    x: float
    y: float
    z: float
    pitch: float = 0.0
    yaw: float = 0.0
    roll: float = 0.0
    fov: float = 90.0
    width: int = 256
    height: int = 144


def default_rig() -> list[CameraConfig]:
    """The study's rig: left/front/right at the windscreen, rear at the back; FOV 90, 256 x 144."""
    return [
        CameraConfig("left", 1.2, -0.25, 1.3, yaw=-45.0),
        CameraConfig("front", 1.2, 0.0, 1.3, yaw=0.0),
        CameraConfig("right", 1.2, 0.25, 1.3, yaw=45.0),
        CameraConfig("rear", -1.5, 0.0, 1.3, yaw=180.0),
    ]


#: Named camera layouts: the study compares 3 and 4 cameras.
CAMERA_LAYOUTS = {3: ("left", "front", "right"), 4: ("left", "front", "right", "rear")}


@dataclass
class BevConfig:
    """BEV grid of targets and trajectory raster (see :class:`bevbench.geometry.BevGrid`)."""

    height: int = 192
    width: int = 192
    resolution: float = 0.2  # metres per pixel
    ego_offset_px: int = 40
    trajectory_spacing_m: float = 4.0  # sparse route keypoints drawn every this many metres
    trajectory_radius_px: int = 3  # disc radius of each keypoint
    # label convention (docs/towns.md): "study" = the study's pipeline (Roach's birdview): lane markings as
    # lines about lane_width_m wide at any grid resolution, route as a route_width_m band along the next
    # route_ahead_m of the route | "painted" = painted-width lane markings, route as its lane area to the grid edge
    labels: str = "study"
    lane_width_m: float = 0.4  # study labels: drawn width of a lane marking (Roach: 2 px at 5 px/m)
    route_width_m: float = 3.2  # study labels: route band width (Roach: 16 px at 5 px/m)
    route_ahead_m: float = 80.0  # study labels: route band along the next 80 m (Roach: 80 route waypoints)
    # target channels in order: the study's road, lane, route, then optionally the dynamic "vehicle" and
    # "pedestrian" (actor footprints at the frame's time; need a dataset generated with traffic)
    channels: list[str] = field(default_factory=lambda: ["road", "lane", "route"])


@dataclass
class TownConfig:
    """Town layer: world raster resolution and lane sampling."""

    raster_resolution: float = 0.1  # metres per pixel of the world semantic map
    lane_sample_m: float = 0.25  # spacing of lane-centre samples
    scene_seed: int = 0  # seed of the off-road 3D scene (buildings, trees, poles)


@dataclass
class GenerateConfig:
    """Dataset generation: which towns and routes, how many frames per split, rendering options."""

    # named data variant (DATA_VARIANTS, applied by resolve() before the preset's and the user's keys): "study" =
    # the study's empty towns and 3 BEV channels | "traffic" = moving vehicles and pedestrians (20 / 20 per km) and
    # the BEV channels road, lane, route, vehicle, pedestrian (docs/dataset.md)
    variant: str = "study"
    train: str = "Town01:01-09"  # `town:route` lists (ranges allowed)
    val: str = "Town01:00"
    test: str = "Town02:00-09"
    frames_train: int = 19287
    frames_val: int = 2000
    frames_test: int = 25376
    max_frames_per_route: int = 0  # 0: no cap (frames are spread over each split's routes by length)
    weather: bool = True  # lighting / weather variation
    weather_drift: bool = True  # conditions drift smoothly along a route (the study's dynamic weather), not only per route
    # ego motion: "study" = driven ego (kinematic bicycle, pure pursuit at 6 m/s, slowing in turns, with the
    # study's expert noisers on throttle and steering; bevbench/towns/driver.py) | "rails" = on the lane centre
    driver: str = "study"
    tick_s: float = 0.1  # simulation tick of the driver (the study's fixed_delta_seconds)
    parked_vehicles: bool = True
    # moving traffic (bevbench/towns/traffic.py): vehicles per km of driving lane, pedestrians per km of
    # sidewalk; 0 in the study presets (the study's towns are empty); the `traffic` data variant sets 20 / 20
    vehicles_per_km: float = 0.0
    pedestrians_per_km: float = 0.0
    # CARLA WeatherParameters assignments forced on every route and frame (scene shifts, docs/robustness.md),
    # e.g. ["sun_altitude_angle=-30", "cloudiness=10"] for night; empty: the seeded per-route weather
    force_weather: list[str] = field(default_factory=list)
    jpeg_quality: int = 90
    workers: int = 2
    seed: int = 0


@dataclass
class DriveConfig:
    """The driven ego of ``generate.driver=study`` (bevbench/towns/driver.py): kinematic bicycle, pure pursuit,
    the study's expert noisers (throttle: 15 events/min, intensity 10, min 2 s; steer: 25/min, 4, 0.5 s)."""

    speed_mps: float = 6.0  # the study's constant-speed agent
    min_speed_mps: float = 2.5
    lat_accel_mps2: float = 1.5  # slows ahead of curves to sqrt(lat_accel / curvature)
    wheelbase_m: float = 2.9  # the rig's vehicle (CARLA's Lincoln MKZ)
    max_steer_deg: float = 70.0  # front-wheel angle at steer = 1 (CARLA's Lincoln MKZ)
    lookahead_m: float = 2.5  # pure pursuit lookahead max(lookahead_m, lookahead_s * speed)
    lookahead_s: float = 0.45
    noise: bool = True  # the study's throttle and steering noisers


@dataclass
class LoaderConfig:
    """Data loading: camera layout, resizing, augmentation, batching."""

    cameras: int = 4  # 3 or 4 (CAMERA_LAYOUTS) ...
    camera_names: list[str] = field(default_factory=list)  # ... or an explicit subset (overrides `cameras`)
    image_height: int = 144  # images are resized to this (intrinsics rescaled accordingly)
    image_width: int = 256
    batch_size: int = 8
    workers: int = 2
    augment: bool = True  # photometric only, training only
    resample: str = "none"  # "none" | "segment" (oversample turns and junctions)
    skip_bad: bool = False  # skip corrupt frames (and log how many) instead of failing
    verify: bool = False  # compare every file read with its route's checksums.csv (CRC32; docs/data-loading.md)
    train: str = "Town01:01-09"
    val: str = "Town01:00"
    test: str = "Town02:00-09"


@dataclass
class TrainConfig:
    """Optimisation, losses, metrics, hardware and tracking."""

    loss: str = "focal"  # "focal" | "l1"
    focal_alpha: float = -1.0  # < 0: no class weighting, as the official CVT's focal loss (alpha -1, gamma 2)
    focal_gamma: float = 2.0
    focal_norm: str = "positives"  # "positives" (per channel: sum / max(#positives, 1)) | "mean" (per-pixel mean)
    channel_weights: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])  # road, lane, route
    pos_weights: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])  # per channel weight of positive pixels (1: the study)
    epochs: int = 50
    max_steps: int = -1
    max_time_min: float = 0.0  # 0: no wall-clock limit
    lr: float = 4e-3
    # the backbone's learning rate is lr x this (1: one rate for the whole network, the study / official CVT)
    backbone_lr_scale: float = 1.0
    # probability that a training sample's route raster is blanked (0: never, the study). A lever against the
    # route-raster shortcut (docs/training.md, "Vision levers"); evaluation always sees the raster
    route_dropout: float = 0.0
    weight_decay: float = 1e-7
    grad_clip: float = 5.0
    pct_start: float = 0.3
    div_factor: float = 10.0
    final_div_factor: float = 10.0
    early_stopping: int = 0  # patience in epochs; 0 disables
    threshold: float = 0.5  # fixed IoU threshold on the sigmoid probability (the headline, as the study's tables)
    # evaluation also selects one threshold per channel on this grid, on the validation routes (loader.val) only,
    # and reports IoU at it on every split ({split}/iou_<channel>_valthr; docs/training.md)
    threshold_grid: list[float] = field(default_factory=lambda: [round(0.05 * i, 2) for i in range(1, 20)])
    seed: int = 0
    accelerator: str = "auto"
    devices: str = "auto"
    num_nodes: int = 1
    strategy: str = "auto"
    precision: str = "32-true"  # Lightning's: 32-true | bf16-mixed (CPU, Ampere+/Hopper GPUs) | 16-mixed (pre-Ampere GPUs)
    tracking_uri: str = ""  # empty: $MLFLOW_TRACKING_URI or sqlite:///<cwd>/mlflow.db
    experiment: str = "bevbench"
    runs_dir: str = "runs"  # checkpoints: runs/<run name>/
    val_every: int = 1
    log_images: bool = True
    figure_frames: int = 4  # fixed validation frames drawn in the per-epoch prediction figure
    log_every_n_steps: int = 10
    channels_last: bool = True  # NHWC memory format for the convolutional network (faster on CPU oneDNN)
    deterministic: bool = True  # torch deterministic algorithms (warn_only where an op has none)


@dataclass
class SweepConfig:
    """The sweep's grid (see ``docs/sweep.md`` and :mod:`bevbench.sweep`).

    ``grid`` entries are dicts with the shorthands ``model``, ``cameras``, ``loss`` and an optional ``name``
    (default ``{model}-{loss}-{n}cam``); any other key is a dotted config override for that entry only
    (``"model.backbone": "resnet18"``). ``seeds`` repeats the grid per seed. ``evaluate`` lists the test
    splits as ``NAME=SPEC``: SPEC is a route list (``Town01:00``), a town (all its routes in the dataset) or
    ``@val`` / ``@test`` (the loader's ``val`` / ``test`` lists).
    """

    grid: list[dict[str, Any]] = field(default_factory=lambda: copy.deepcopy(STUDY_GRID))
    seeds: list[int] = field(default_factory=lambda: [0])
    evaluate: list[str] = field(default_factory=lambda: ["Town01=@val", "Town02=Town02"])
    dir: str = "sweeps"  # sweep state folder under train.runs_dir: <runs_dir>/<dir>/<sweep key>/


@dataclass
class RecordConfig:
    """``bevbench record``: a real CARLA server (see ``docs/recording.md`` and :mod:`bevbench.record`)."""

    host: str = "localhost"
    port: int = 2000
    tm_port: int = 8000  # the Traffic Manager's RPC port (moving traffic: generate.vehicles_per_km > 0)
    timeout_s: float = 20.0  # every server call, tick and sensor read
    load_timeout_s: float = 120.0  # load_world / generate_opendrive_world (a cold load of a big map is slow)
    mode: str = "teleport"  # "teleport" (set_transform along the route) | "drive" (pure pursuit + PID)
    spacing_m: float = 2.0  # frame spacing of routes outside the generate splits (splits use the generator's)
    fixed_delta_s: float = 0.05  # synchronous-mode time step (s)
    settle_ticks: int = 1  # teleport: ticks after set_transform before the capture tick
    vehicle: str = "vehicle.lincoln.mkz_2020"
    target_speed_mps: float = 6.0  # drive mode
    turn_speed_mps: float = 4.0  # drive mode, on turn / junction segments
    lookahead_m: float = 5.0
    wheelbase_m: float = 2.9
    max_steer_deg: float = 70.0  # front-wheel angle at steer = 1
    kp: float = 0.5
    ki: float = 0.05
    kd: float = 0.0
    max_lateral_m: float = 3.0  # drive mode: further off the route is an error
    stuck_s: float = 30.0  # drive mode: simulated seconds without progress is an error
    noise: bool = True  # drive mode: the study's expert noisers on steer and throttle (False: noise-free follower)


@dataclass
class Config:
    """The full resolved config of a job."""

    preset: str = "paper"
    bev: BevConfig = field(default_factory=BevConfig)
    rig: list[CameraConfig] = field(default_factory=default_rig)
    town: TownConfig = field(default_factory=TownConfig)
    generate: GenerateConfig = field(default_factory=GenerateConfig)
    drive: DriveConfig = field(default_factory=DriveConfig)
    loader: LoaderConfig = field(default_factory=LoaderConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    sweep: SweepConfig = field(default_factory=SweepConfig)
    record: RecordConfig = field(default_factory=RecordConfig)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (JSON-able); ``model`` with one nested dict per registered model's section."""
        out = {f.name: (self.model.to_dict() if f.name == "model" else dataclasses.asdict(getattr(self, f.name))
                        if dataclasses.is_dataclass(getattr(self, f.name)) else copy.deepcopy(getattr(self, f.name)))
               for f in dataclasses.fields(self)}
        out["rig"] = [dataclasses.asdict(c) for c in self.rig]
        return out

    def flat(self) -> dict[str, Any]:
        """Flattened ``section.key -> value`` dict, e.g. for ``mlflow.log_params``."""
        out: dict[str, Any] = {}

        def walk(prefix: str, value: Any) -> None:
            if isinstance(value, dict):
                for k, v in value.items():
                    walk(f"{prefix}.{k}" if prefix else k, v)
            else:
                out[prefix] = value

        walk("", self.to_dict())
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Config":
        """Inverse of :meth:`to_dict` (unknown keys are an error)."""
        cfg = cls()
        for key, value in data.items():
            if key == "rig":
                cfg.rig = [CameraConfig(**c) for c in value]
            elif key == "preset":
                cfg.preset = value
            elif key == "model":
                load_model_section(cfg.model, value)
            else:
                section = getattr(cfg, key, None)
                if section is None or not dataclasses.is_dataclass(section):
                    raise BevbenchError(f"unknown config section {key!r}", field=key)
                for k, v in value.items():
                    _set_field(section, k, v, f"{key}.{k}")
        cfg.bev.channels = validate_channels(cfg.bev.channels)
        return cfg
