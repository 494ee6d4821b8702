"""Named presets and variants of :mod:`bevbench.config`: the study's sweep grid, the model and data variants
(bundles of dotted-key deltas from the defaults) and the presets (``paper``, ``quick``, ``smoke``).

Plain data, importing nothing of bevbench: :func:`bevbench.config.overrides.resolve` applies them (and
:func:`~bevbench.config.overrides.variant_deltas` expands a variant against the schema's defaults). Everything
here is re-exported by :mod:`bevbench.config` (import it from there).
"""
from __future__ import annotations

from typing import Any

#: The study's grid (``bevbench sweep``): CVT {3, 4 cameras} x {focal, L1} and UNet 4 cameras x {focal, L1}.
STUDY_GRID: list[dict[str, Any]] = [
    {"model": "cvt", "cameras": 3, "loss": "focal"},
    {"model": "cvt", "cameras": 3, "loss": "l1"},
    {"model": "cvt", "cameras": 4, "loss": "focal"},
    {"model": "cvt", "cameras": 4, "loss": "l1"},
    {"model": "unet", "cameras": 4, "loss": "focal"},
    {"model": "unet", "cameras": 4, "loss": "l1"},
]
#: The extended grid (``bevbench sweep --grid extended``): the study's six, then the calibrated lifting model
#: (``lift``, bevbench/models/lift.py) at the CVT's camera layouts and losses: beyond the study, its rows have no
#: study reference.
EXTENDED_GRID: list[dict[str, Any]] = [
    *STUDY_GRID,
    {"model": "lift", "cameras": 3, "loss": "focal"},
    {"model": "lift", "cameras": 4, "loss": "focal"},
    {"model": "lift", "cameras": 4, "loss": "l1"},
]
#: Named grids of ``bevbench sweep --grid`` (the default is the study's).
GRIDS: dict[str, list[dict[str, Any]]] = {"study": STUDY_GRID, "extended": EXTENDED_GRID}
#: The study's two architectures (its findings F1-F7 compare them): the model names of the study grid.
STUDY_MODELS: tuple[str, ...] = tuple(dict.fromkeys(e["model"] for e in STUDY_GRID))


#: The config key naming a model variant.
VARIANT_KEY = "model.variant"
#: Named model variants: bundles of dotted-key deltas from the defaults (docs/models.md has what each costs and
#: saves). ``study`` is the study / official CVT (the defaults); ``fast`` the CPU-oriented choices. Both affect
#: the CVT only (the UNet resizes its input to ``model.unet.input_*`` whatever the variant).
MODEL_VARIANTS: dict[str, dict[str, Any]] = {
    "study": {},
    "fast": {
        "model.cvt.image_height": 112,  # the CVT resizes the 256 x 144 camera images to 200 x 112 (same aspect)
        "model.cvt.image_width": 200,
        "model.cvt.taps": [3, 4],  # stride 8 (B4: 56 ch) instead of the official stride 4 (B4: 32 ch): 4x fewer keys
        "model.cvt.decoder_channels": [64, 32, 16],  # instead of the official 128-128-64 (the 192 x 192 stage)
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


# Preset deltas from the defaults (bevbench/config/schema.py; the defaults are the paper protocol: the study's images,
# architecture and schedule). A preset's ``model.variant`` picks a MODEL_VARIANTS bundle; its other keys apply on top of it.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        "model.variant": "study",  # 256 x 144 camera images, official CVT scales and decoder, 50 epochs
        "model.backbone": "efficientnet_b4",  # the study's backbone with its ImageNet weights (timm's hub)
        "model.pretrained": "imagenet",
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
        # the quick protocol's one difference from the study's weights (docs/models.md, "Backbone weights"): the
        # study's EfficientNet-B4 ImageNet weights need a model hub; Google's EfficientNet-Lite0 ImageNet weights
        # install from the package index with bevbench itself (and cost 4.5 instead of 22 ms per 200 x 112 image)
        "model.backbone": "tf_efficientnet_lite0",
        "model.pretrained": "imagenet",
        # the study's BEV grid (192 x 192 at 0.2 m/px, lanes 2 px wide under the study labels): at 0.4 m/px the
        # 0.4 m lane lines were 1-px dashes and no model learned them in 250 steps (docs/training.md)
        "model.cvt.dim": 64,
        "model.cvt.bev_query": 24,
        "model.cvt.decoder_channels": [32, 16, 16],  # 24 -> 192 = the study's BEV grid
        "model.unet.input_height": 128,
        "model.unet.input_width": 128,
        # the lifting model at CPU scale (docs/models.md, Lift): 200 x 112 into the backbone like the fast CVT,
        # 48 feature channels, six heights to 2.5 m, a lighter BEV U-Net (0.73 M parameters, 2.0 GFLOPs)
        "model.lift.image_height": 112,
        "model.lift.image_width": 200,
        "model.lift.feat_channels": 48,
        "model.lift.z_max": 2.5,
        "model.lift.z_levels": 6,
        "model.lift.bev_channels": [32, 64, 96],
        "model.lift.bev_blocks": [1, 1, 2],
        "model.lift.route_channels": 16,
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
        "model.pretrained": "none",  # random weights: the tests' tiny models learn nothing either way
        # the tests' backbone: Lite0 trains a smoke step 3-6x faster than B4 (CVT 0.20 vs 0.61 s, UNet 0.08 vs
        # 0.51 s, one thread) and builds in 0.1 s instead of 1.7; tests that need B4 name it
        "model.backbone": "tf_efficientnet_lite0",
        "model.cvt.dim": 32,
        "model.cvt.heads": 2,
        "model.cvt.bev_query": 12,
        "model.cvt.refine_blocks": 1,
        "model.cvt.decoder_channels": [16, 16],  # 12 -> 48 = the smoke BEV grid
        "model.unet.input_height": 64,
        "model.unet.input_width": 64,
        "model.unet.decoder_channels": [64, 32, 16, 16, 8],
        "model.lift.feat_channels": 16,
        "model.lift.z_levels": 4,
        "model.lift.bev_channels": [16, 32],
        "model.lift.bev_blocks": [1, 1],
        "model.lift.route_channels": 8,
    },
}
