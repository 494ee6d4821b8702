"""One config system: nested dataclasses, named presets (``smoke``, ``quick``, ``paper``), dotted overrides.

``resolve(preset, overrides)`` gives the full :class:`Config` of a run; ``config.to_dict()`` is what every run
logs to MLflow. Every CLI flag maps onto a dotted key (``train.epochs``, ``loader.batch_size`` ...), and
``--set key=value`` reaches any key. Sections are owned by the subsystem they configure; add a field to a
section with a default and, where a preset differs, in ``PRESETS``.
"""
from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from bevbench.errors import BevbenchError, unknown_name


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
class ModelConfig:
    """Network choice and its hyper-parameters (both models share the backbone factory)."""

    name: str = "cvt"  # "cvt" | "unet"
    # named bundle of deltas (MODEL_VARIANTS, applied by resolve() before the preset's and the user's keys):
    # "study" = the study / official CVT (these defaults) | "fast" = the CPU-oriented choices (docs/models.md)
    variant: str = "study"
    backbone: str = "efficientnet_b4"
    pretrained_file: str = ""  # local weights file for the backbone; empty: random init, never a download
    trajectory: str = "query"  # CVT trajectory conditioning: "query" (fuse into BEV queries) | "camera"
    dim: int = 128  # CVT embedding width
    heads: int = 4
    bev_query: int = 24  # CVT learned BEV query side (cells); decoder upsamples to the BEV grid
    unet_input_height: int = 192  # UNet: common size every camera image and the trajectory are resized to
    unet_input_width: int = 192
    # CVT input size: 0 x 0 = the camera images as the loader gives them (study: 256 x 144, no resize); else the
    # CVT resizes them to this inside its forward (K stays in loader pixels; the UNet is not affected)
    cvt_image_height: int = 0
    cvt_image_width: int = 0
    # backbone taps (bevbench/models/backbone.py indexing): official CVT 2 = stride 4 / 32 ch and 4 = stride 16 /
    # 112 ch of EfficientNet-B4 (the fast variant taps 3 = stride 8 / 56 ch instead)
    cvt_taps: list[int] = field(default_factory=lambda: [2, 4])  # one cross-view attention scale per tap
    cvt_refine_blocks: int = 2  # ResNet bottlenecks after each scale's attention (official middle: [2, 2])
    decoder_channels: list[int] = field(default_factory=lambda: [128, 128, 64])  # CVT: one x2 upsampling each
    unet_taps: list[int] = field(default_factory=lambda: [1, 2, 3, 5, 7])  # strides 2, 4, 8, 16, 32
    unet_decoder_channels: list[int] = field(default_factory=lambda: [256, 128, 64, 32, 16])  # deepest first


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


#: The study's grid (``bevbench sweep``): CVT {3, 4 cameras} x {focal, L1} and UNet 4 cameras x {focal, L1}.
STUDY_GRID: list[dict[str, Any]] = [
    {"model": "cvt", "cameras": 3, "loss": "focal"},
    {"model": "cvt", "cameras": 3, "loss": "l1"},
    {"model": "cvt", "cameras": 4, "loss": "focal"},
    {"model": "cvt", "cameras": 4, "loss": "l1"},
    {"model": "unet", "cameras": 4, "loss": "focal"},
    {"model": "unet", "cameras": 4, "loss": "l1"},
]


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
        """Plain nested dict (JSON-able)."""
        return dataclasses.asdict(self)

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
            else:
                section = getattr(cfg, key, None)
                if section is None or not dataclasses.is_dataclass(section):
                    raise BevbenchError(f"unknown config section {key!r}", field=key)
                for k, v in value.items():
                    _set_field(section, k, v, f"{key}.{k}")
        cfg.bev.channels = validate_channels(cfg.bev.channels)
        return cfg


#: The config key naming a model variant.
VARIANT_KEY = "model.variant"
#: Named model variants: bundles of dotted-key deltas from the defaults (docs/models.md has what each costs and
#: saves). ``study`` is the study / official CVT (the defaults); ``fast`` the CPU-oriented choices. Both affect
#: the CVT only (the UNet resizes its input to ``model.unet_input_*`` whatever the variant).
MODEL_VARIANTS: dict[str, dict[str, Any]] = {
    "study": {},
    "fast": {
        "model.cvt_image_height": 112,  # the CVT resizes the 256 x 144 camera images to 200 x 112 (same aspect)
        "model.cvt_image_width": 200,
        "model.cvt_taps": [3, 4],  # stride 8 / 56 ch instead of the official stride 4 / 32 ch (4x fewer keys)
        "model.decoder_channels": [64, 32, 16],  # instead of the official 128-128-64 (the 192 x 192 stage)
    },
}
#: The config key naming a data variant.
DATA_VARIANT_KEY = "generate.variant"
#: Named data variants (docs/dataset.md): ``study`` = the study's empty towns and its three BEV channels (the
#: defaults); ``traffic`` = moving vehicles and pedestrians, and their footprints as two more BEV channels.
DATA_VARIANTS: dict[str, dict[str, Any]] = {
    "study": {},
    "traffic": {
        "generate.vehicles_per_km": 20.0,
        "generate.pedestrians_per_km": 20.0,
        "bev.channels": ["road", "lane", "route", "vehicle", "pedestrian"],
    },
}
#: Every variant key and its bundles, in the order resolve() applies them.
VARIANTS: dict[str, dict[str, dict[str, Any]]] = {VARIANT_KEY: MODEL_VARIANTS, DATA_VARIANT_KEY: DATA_VARIANTS}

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


# Preset deltas from the defaults above (the defaults are the paper protocol: the study's images, architecture
# and schedule). A preset's ``model.variant`` picks a MODEL_VARIANTS bundle; its other keys apply on top of it.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        "model.variant": "study",  # 256 x 144 camera images, official CVT scales and decoder, 50 epochs
    },
    "quick": {
        "generate.frames_train": 3600,
        "generate.frames_val": 300,
        "generate.frames_test": 600,
        "train.epochs": 4,
        # a step budget (not wall-clock) keeps quick runs deterministic and resumable to equal metrics, and gives
        # every model the same number of updates; 250 steps of batch 4 (about 6 min for the 4-camera CVT on 2 CPU
        # cores) keep the six-model quick sweep, evaluation included, within 45 minutes
        "train.max_steps": 250,
        "loader.batch_size": 4,  # official CVT batch; twice the updates of 8 in the same CPU time
        # lane positives weighted 3: after 250 steps a model cannot tell where the dashes of a broken line are (3 m
        # paint, 6 m gap), so its lane posterior along a line is about the duty cycle, 1/3, and nothing crosses
        # the study's fixed 0.5 threshold; weight 3 puts a 1/3 posterior above the loss's decision point (1/4)
        "train.pos_weights": [1.0, 3.0, 1.0],
        "model.variant": "fast",  # CPU-oriented CVT: 200 x 112 inside, stride-8 taps (docs/models.md)
        # the study's BEV grid (192 x 192 at 0.2 m/px, lanes 2 px wide under the study labels): at 0.4 m/px the
        # 0.4 m lane lines were 1-px dashes and no model learned them in 250 steps (docs/training.md)
        "model.dim": 64,
        "model.bev_query": 24,
        "model.decoder_channels": [32, 16, 16],  # 24 -> 192 = the study's BEV grid
        "model.unet_input_height": 128,
        "model.unet_input_width": 128,
    },
    "smoke": {
        "generate.train": "Town01:01-02",
        "generate.val": "Town01:00",
        "generate.test": "Town02:00-01",
        "generate.frames_train": 16,
        "generate.frames_val": 8,
        "generate.frames_test": 8,
        "generate.workers": 1,
        "loader.train": "Town01:01-02",
        "loader.test": "Town02:00-01",
        "loader.batch_size": 4,
        "loader.workers": 0,
        "loader.image_height": 64,
        "loader.image_width": 112,
        "bev.height": 48,
        "bev.width": 48,
        "bev.resolution": 0.8,
        "bev.ego_offset_px": 10,
        "bev.trajectory_radius_px": 1,
        "train.epochs": 1,
        "train.max_steps": 4,
        "model.dim": 32,
        "model.heads": 2,
        "model.bev_query": 12,
        "model.cvt_refine_blocks": 1,
        "model.decoder_channels": [16, 16],  # 12 -> 48 = the smoke BEV grid
        "model.unet_input_height": 64,
        "model.unet_input_width": 64,
        "model.unet_decoder_channels": [64, 32, 16, 16, 8],
    },
}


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
        section_name, _, name = key.partition(".")
        section = getattr(cfg, section_name, None)
        if not name or section is None or not dataclasses.is_dataclass(section):
            raise BevbenchError("unknown config key (expected section.key)", field=key)
        _set_field(section, name, value, key)
    cfg.bev.channels = validate_channels(cfg.bev.channels)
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
