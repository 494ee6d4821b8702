"""What a training fit (:mod:`bevbench.training.run`) and an evaluation pass (:mod:`bevbench.training.evaluation`)
share before Lightning starts: the run folder's file names, a run's default name and tags, the checks of the
model / loss / camera names and of the precision, the device argument, and the seeding."""
from __future__ import annotations

from typing import Any

from bevbench.config import CAMERA_LAYOUTS, Config
from bevbench.errors import BevbenchError, unknown_name

#: The run folder's ``run.json`` (run id, tracking URI, experiment, run name) and its checkpoints.
RUN_FILE = "run.json"
BEST, LAST = "best.ckpt", "last.ckpt"
#: ``train.precision`` values passed to Lightning's Trainer (docs/sweep.md: which GPU takes which).
PRECISIONS = ("32-true", "bf16-mixed", "16-mixed", "bf16-true", "16-true", "64-true")


def default_run_name(cfg: Config) -> str:
    """``{model}-{loss}-{n}cam``, plus ``-s{seed}`` when the seed is not 0 (so seeds get their own folders)."""
    from bevbench.training.module import n_cameras

    name = f"{cfg.model.name}-{cfg.train.loss}-{n_cameras(cfg)}cam"
    return name if int(cfg.train.seed) == 0 else f"{name}-s{int(cfg.train.seed)}"


def validate_names(cfg: Config) -> None:
    """Model, loss and camera layout must be known names (one-line :class:`BevbenchError` listing valid ones)."""
    from bevbench.models import registry
    from bevbench.training.losses import LOSSES

    registry.require_name(cfg.model.name, "model")
    if cfg.train.loss not in LOSSES:
        raise unknown_name("loss", cfg.train.loss, LOSSES)
    if not cfg.loader.camera_names and cfg.loader.cameras not in CAMERA_LAYOUTS:
        raise unknown_name("cameras", str(cfg.loader.cameras), [str(k) for k in CAMERA_LAYOUTS])


#: ``weights.source`` of a network without the shared backbone.
NO_BACKBONE = "no shared backbone"


def with_normalisation(cfg: Config) -> Config:
    """``cfg`` with ``model.image_mean`` / ``model.image_std`` filled in from its backbone's weights when empty (a
    copy; ``cfg`` itself when they are set): what a run logs, and what its loader, its blind image and its
    robustness corruptions read."""
    import copy

    from bevbench.data.dataset import image_normalisation

    if len(cfg.model.image_mean) == 3 and len(cfg.model.image_std) == 3:
        return cfg
    out = copy.deepcopy(cfg)
    mean, std = image_normalisation(out.model)
    out.model.image_mean, out.model.image_std = [float(v) for v in mean], [float(v) for v in std]
    return out


def weights_record(net) -> dict[str, str]:
    """The params of a network's backbone weights: ``weights.backbone``, ``weights.source`` (``none``,
    ``imagenet:<package>==<version>``, ``imagenet:timm-hub:<id>``, ``file:<path>``; :data:`NO_BACKBONE` for a network
    without the shared backbone, e.g. a test's tiny model), ``weights.sha256``."""
    from bevbench.training.module import backbones

    found = [b.weights for b in backbones(net) if getattr(b, "weights", None) is not None]
    if not found:  # a model of its own without the shared backbone (e.g. a test's tiny model): say so
        return {"weights.backbone": "", "weights.source": NO_BACKBONE, "weights.sha256": ""}
    w = found[0]
    return {"weights.backbone": str(w.backbone), "weights.source": str(w.source), "weights.sha256": str(w.sha256 or "")}


def run_tags(cfg: Config, extra: dict[str, Any] | None = None) -> dict[str, str]:
    """MLflow tags of a training run: model, loss, cameras, seed, preset, bev_channels (+ ``extra``)."""
    from bevbench.training.module import n_cameras

    tags = {"model": cfg.model.name, "loss": cfg.train.loss, "cameras": str(n_cameras(cfg)), "seed": str(cfg.train.seed), "preset": cfg.preset}
    tags["bev_channels"] = ",".join(cfg.bev.channels)
    tags.update({str(k): str(v) for k, v in (extra or {}).items()})
    return tags


def _devices(value: str | int) -> str | int | list[int]:
    text = str(value).strip()
    if text.lstrip("-").isdigit():
        return int(text)
    if "," in text:
        try:
            return [int(v) for v in text.split(",") if v.strip()]
        except ValueError as exc:
            raise BevbenchError(f"bad device list {text!r}", field="train.devices") from exc
    return text


def validate_precision(cfg: Config) -> str:
    """``train.precision`` checked against :data:`PRECISIONS` and the accelerator (fp16 AMP needs a GPU)."""
    precision = str(cfg.train.precision).strip()
    if precision not in PRECISIONS:
        raise BevbenchError(f"unknown precision {precision!r}; valid: {', '.join(PRECISIONS)}", field="train.precision")
    if precision.startswith("16") and str(cfg.train.accelerator).strip() == "cpu":
        raise BevbenchError(f"{precision} (float16) needs a GPU; on CPU use bf16-mixed or 32-true", field="train.precision")
    return precision



def seed(cfg: Config) -> None:
    """Seed Python, numpy and torch (and the loader workers) from ``train.seed``; deterministic algorithms on request."""
    import lightning as L
    import torch

    L.seed_everything(int(cfg.train.seed), workers=True, verbose=False)
    if cfg.train.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)

