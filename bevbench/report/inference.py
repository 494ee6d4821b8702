"""Checkpoints of a sweep's children: finding them, loading one network per model, running it on one frame and on
the blind version of it (the inference grid) and timing each architecture once at batch 1 (the efficiency table)."""
from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from bevbench.data import format as fmt
from bevbench.report import tables as T
from bevbench.report.data import Sweep, download_artifact

log = logging.getLogger(__name__)


def find_checkpoint(sweep: Sweep, run: pd.Series, cache: Path) -> Path | None:
    """A child's checkpoint: a ``*.ckpt`` artifact (``checkpoints/best.ckpt`` preferred), else ``best.ckpt`` in
    the run folder (tag ``run_dir``, else ``<train.runs_dir>/<run name>/``)."""
    client = sweep.client()
    found: list[str] = []

    def walk(path: str | None, depth: int = 0) -> None:
        if depth > 3:
            return
        for info in client.list_artifacts(run["run_id"], path):
            if info.is_dir:
                walk(info.path, depth + 1)
            elif info.path.endswith(".ckpt"):
                found.append(info.path)

    try:
        walk(None)
    except Exception as exc:  # an unreachable artifact store: fall back to the local folder
        log.warning("cannot list artifacts of %s: %s", run["run_id"], exc)
    if found:
        found.sort(key=lambda p: (0 if "best" in Path(p).name else 1, p))
        local = download_artifact(sweep, run["run_id"], found[0], cache / run["run_id"])
        if local is not None:
            return local
    run_dir = run.get("tags.run_dir")
    if not isinstance(run_dir, str) or not run_dir:
        run_dir = Path(str(run.get("params.train.runs_dir") or "runs")) / str(run.get("tags.mlflow.runName") or run["label"])
    local = Path(run_dir) / "best.ckpt"
    return local if local.is_file() else None



@dataclass
class Loaded:
    module: Any
    cameras: list[str]
    image_size: tuple[int, int]
    threshold: float
    channels: tuple[str, ...] = tuple(fmt.CHANNELS)  # the BEV channels the network predicts (its bev.channels)
    normalisation: tuple = ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))  # (mean, std) of its camera images
    model: str = ""  # the registry name of its model (model.name)
    architecture: str = ""  # what decides its speed: model, cameras, its model section, backbone, sizes (not the loss)


def architecture_key(cfg) -> str:
    """What a network's speed depends on, as one string: the model name, the number of cameras, the model's own
    config section (``model.<name>``), the backbone, the image size, the BEV grid and the channel count; not the
    loss, the seed or the training budget, so two children that differ only in those share it."""
    from bevbench.training.module import n_cameras

    options = cfg.model.options()
    section = dataclasses.asdict(options) if dataclasses.is_dataclass(options) else {}
    return json.dumps({"model": cfg.model.name, "cameras": n_cameras(cfg), "section": section, "backbone": cfg.model.backbone,
                       "image": [cfg.loader.image_height, cfg.loader.image_width], "bev": [cfg.bev.height, cfg.bev.width],
                       "channels": len(cfg.bev.channels)}, sort_keys=True, default=str)


def load_models(sweep: Sweep, runs: pd.DataFrame, cache: Path, notes: list[str]) -> dict[str, Loaded]:
    """One loaded network per model label (its first seed), keyed by label; missing checkpoints are noted."""
    from bevbench.data.datamodule import camera_names
    from bevbench.data.dataset import image_normalisation
    from bevbench.training.module import load_checkpoint

    out = {}
    for label in T.order_models(runs["label"]):
        run = runs[runs["label"] == label].sort_values("seed").iloc[0]
        ckpt = find_checkpoint(sweep, run, cache)
        if ckpt is None:
            notes.append(f"{label}: no checkpoint (artifact or runs/{label}/best.ckpt); left out of the inference grid and timing")
            continue
        module = load_checkpoint(ckpt)
        cfg = module.cfg
        norm = image_normalisation(cfg.model)
        out[label] = Loaded(module, camera_names(cfg.loader), (int(cfg.loader.image_height), int(cfg.loader.image_width)), float(cfg.train.threshold),
                            tuple(cfg.bev.channels), (tuple(norm[0]), tuple(norm[1])), str(cfg.model.name), architecture_key(cfg))
    return out


def _dataset_key(m: Loaded) -> tuple:
    return (tuple(m.cameras), m.image_size, tuple(m.channels), m.normalisation)


def _datasets(data_dir: Path, town: str, route: int, models: dict[str, Loaded]):
    from bevbench.data.dataset import RouteDataset

    cache: dict[tuple, Any] = {}
    for m in models.values():
        key = _dataset_key(m)
        if key not in cache:
            cache[key] = RouteDataset(data_dir, town, route, m.cameras, m.image_size, channels=list(m.channels), normalisation=m.normalisation)
    return cache


def _predict(m: Loaded, batch: dict[str, Any], headings: dict[str, str]) -> tuple[np.ndarray, dict[str, float]]:
    """One network's thresholded prediction {0,1} [C,h,w] on a one-frame batch and its IoU per heading."""
    import torch

    from bevbench.training.metrics import per_frame_iou

    with torch.inference_mode():
        probs = torch.sigmoid(m.module(batch).float())  # [1,C,h,w]
    iou = per_frame_iou(probs, batch["bev"], m.threshold)[0].tolist()  # [C] in m.channels order
    return (probs[0] > m.threshold).numpy().astype(np.uint8), {h: iou[m.channels.index(k)] for h, k in headings.items() if k in m.channels}


def blind_image(m: Loaded, height: int, width: int) -> np.ndarray:
    """What the blind pass shows a model in every camera, for display: the zero image denormalised with the
    model's own normalisation (its mean image), RGB uint8 [height,width,3]."""
    import torch

    from bevbench.data.dataset import denormalize_images

    rgb = denormalize_images(torch.zeros(3, height, width), m.normalisation)  # [3,H,W] in 0..255
    return rgb.clamp(0, 255).round().to(torch.uint8).permute(1, 2, 0).numpy()  # [H,W,3]


def run_inference(models: dict[str, Loaded], data_dir: Path, town: str, route: int, frame: int) -> dict[str, Any]:
    """Each model's prediction {0,1} [C,h,w] on one frame (C = its ``bev.channels``; ``pred_channels`` names them)
    and its per-frame IoU per channel, the same on the blind input (``blind_preds``, ``blind_ious``: every camera
    image the normalisation's mean image, the route raster kept; ``blind_images``: that image per model, for
    display), and the frame's raw inputs (``gt`` of every channel some model predicts, ``channels`` naming them)."""
    from bevbench.data.dataset import collate_batch
    from bevbench.training.module import blind_batch

    datasets = _datasets(data_dir, town, route, models)
    preds, ious, pred_channels, blind_preds, blind_ious, blind_images = {}, {}, {}, {}, {}, {}
    headings = {**T.IOU_COLUMNS, **T.EXTRA_IOU_COLUMNS}
    for label, m in models.items():
        ds = datasets[_dataset_key(m)]
        batch = collate_batch([ds[ds.frames.index(frame)]])
        preds[label], ious[label] = _predict(m, batch, headings)
        blind_preds[label], blind_ious[label] = _predict(m, blind_batch(batch), headings)
        blind_images[label] = blind_image(m, *m.image_size)
        pred_channels[label] = list(m.channels)
    channels = [c for c in (*fmt.CHANNELS, *T.EXTRA_IOU_COLUMNS.values()) if any(c in m.channels for m in models.values())]
    # raw inputs at the stored size (all cameras of the widest rig among the models)
    rdir = fmt.route_dir(data_dir, town, route)
    cams = max((m.cameras for m in models.values()), key=len)
    images = [fmt.read_image(fmt.image_path(rdir, c, frame)) for c in cams]
    return {
        "images": images,
        "cameras": cams,
        "trajectory": fmt.read_trajectory(fmt.trajectory_path(rdir, frame)),
        "gt": fmt.read_bev(fmt.bev_path(rdir, frame), channels=channels),  # [C,h,w] of `channels`
        "channels": channels,
        "preds": preds,
        "pred_channels": pred_channels,
        "ious": ious,
        "blind_preds": blind_preds,
        "blind_ious": blind_ious,
        "blind_images": blind_images,
    }


#: Timed rounds per architecture (the best one counts), after one warm-up round.
SPEED_ROUNDS = 5


@dataclass
class Speed:
    """Frames/s per label, measured once per architecture (:func:`architecture_key`) and shared by the labels of
    one; ``architecture``: label -> a readable name of its architecture; how it was timed in the other fields."""

    params: dict[str, int]
    fps: dict[str, float]
    architecture: dict[str, str]
    timed: dict[str, str]  # architecture name -> the label whose network was timed
    rounds: int
    frames: int
    threads: int
    batch: int = 1

    def describe(self, device: str = "cpu") -> str:
        return (f"batch {self.batch}, {device}, {self.threads} thread{'s' if self.threads != 1 else ''}, one process: per architecture "
                f"(model, cameras, its model.<name> section; not the loss) one warm-up round, then the best of {self.rounds} timed rounds "
                f"of {self.frames} frame{'s' if self.frames != 1 else ''} (model forward only, data loading excluded)")


def measure_speed(models: dict[str, Loaded], data_dir: Path, town: str, route: int, frames: int = 5, rounds: int = SPEED_ROUNDS) -> Speed:
    """Parameters and frames/s at batch 1, once per architecture: the first label of each (paper order) is timed
    in this process on ``frames`` consecutive frames of the route, one warm-up round then the best of ``rounds``
    timed rounds (frames / the round's time); every label of that architecture gets its numbers."""
    import torch

    from bevbench.data.dataset import collate_batch

    rounds = max(int(rounds), SPEED_ROUNDS)
    datasets = _datasets(data_dir, town, route, models)
    groups: dict[str, list[str]] = {}
    for label, m in models.items():
        groups.setdefault(m.architecture, []).append(label)
    names = _architecture_names(models, groups)
    speed = Speed({}, {}, {}, {}, rounds, int(frames), int(torch.get_num_threads()))
    for key, labels in groups.items():
        m = models[labels[0]]
        ds = datasets[_dataset_key(m)]
        n = min(frames, len(ds))
        speed.frames = min(speed.frames, n)
        batches = [collate_batch([ds[i]]) for i in range(n)]
        params = int(sum(p.numel() for p in m.module.net.parameters()))
        best = 0.0
        with torch.inference_mode():
            for r in range(rounds + 1):  # round 0 warms up
                t0 = time.perf_counter()
                for b in batches:
                    m.module(b)
                if r:
                    best = max(best, n / (time.perf_counter() - t0))
        speed.timed[names[key]] = labels[0]
        for label in labels:
            speed.params[label], speed.fps[label], speed.architecture[label] = params, best, names[key]
    return speed


def _architecture_names(models: dict[str, Loaded], groups: dict[str, list[str]]) -> dict[str, str]:
    """Readable names of the architectures: ``cvt, 4 cameras``; ``#2``... where two differ only in their sections."""
    base = {key: f"{models[labels[0]].model}, {len(models[labels[0]].cameras)} cameras" for key, labels in groups.items()}
    out = {}
    for key, name in base.items():
        same = [k for k, v in base.items() if v == name]
        out[key] = name if len(same) == 1 else f"{name} #{same.index(key) + 1}"
    return out
