"""One config system: nested dataclasses, named presets (``smoke``, ``quick``, ``paper``), dotted overrides.

``resolve(preset, overrides)`` gives the full :class:`Config` of a run; ``config.to_dict()`` is what every run
logs to MLflow. Every CLI flag maps onto a dotted key (``train.epochs``, ``loader.batch_size`` ...), and
``--set key=value`` reaches any key. Sections are owned by the subsystem they configure.

The package, bottom up (no module imports one that imports it):

* :mod:`~bevbench.config.parse`: one key's value coerced to its field's type, route lists, the BEV channel list;
* :mod:`~bevbench.config.presets`: ``PRESETS``, the model and data ``VARIANTS``, the study's ``STUDY_GRID``
  (plain data);
* :mod:`~bevbench.config.model`: the ``model`` section: common keys and one sub-section per registered model
  (``model.<name>.<key>``, the dataclass its file registered), old flat keys mapped;
* :mod:`~bevbench.config.schema`: the sections' dataclasses and :class:`Config` -- add a field to a section with
  a default there and, where a preset differs, in ``PRESETS``;
* :mod:`~bevbench.config.overrides`: :func:`variant_deltas`, :func:`apply_overrides`, :func:`resolve`.

Import every name from here (``from bevbench.config import resolve, Config``).
"""
from bevbench.config.overrides import apply_overrides, resolve, variant_deltas
from bevbench.config.parse import (OPTIONAL_CHANNELS, STUDY_CHANNELS, _set_field, parse_route_list, parse_set_args,
                                   per_channel, route_list_towns, validate_channels)
from bevbench.config.model import IMAGENET_MEAN, IMAGENET_STD, ModelConfig
from bevbench.config.presets import (DATA_VARIANT_KEY, DATA_VARIANTS, EXTENDED_GRID, GRIDS, MODEL_VARIANTS, PRESETS,
                                     STUDY_GRID, STUDY_MODELS, VARIANT_KEY, VARIANTS)
from bevbench.config.schema import (CAMERA_LAYOUTS, BevConfig, CameraConfig, Config, DriveConfig, GenerateConfig,
                                    LoaderConfig, RecordConfig, SweepConfig, TownConfig, TrainConfig,
                                    default_rig)

__all__ = [
    "CAMERA_LAYOUTS", "DATA_VARIANTS", "DATA_VARIANT_KEY", "EXTENDED_GRID", "GRIDS", "IMAGENET_MEAN", "IMAGENET_STD",
    "MODEL_VARIANTS", "STUDY_MODELS", "OPTIONAL_CHANNELS", "PRESETS",
    "STUDY_CHANNELS", "STUDY_GRID", "VARIANTS", "VARIANT_KEY", "BevConfig", "CameraConfig", "Config", "DriveConfig",
    "GenerateConfig", "LoaderConfig", "ModelConfig", "RecordConfig", "SweepConfig", "TownConfig", "TrainConfig",
    "_set_field", "apply_overrides", "default_rig", "parse_route_list", "parse_set_args", "per_channel", "resolve",
    "route_list_towns", "validate_channels", "variant_deltas",
]
