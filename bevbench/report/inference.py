"""Checkpoints of a sweep's children: finding them, loading one network per model, running it on one frame
(the inference grid) and timing it at batch 1 (the efficiency table)."""
from __future__ import annotations

import logging
import statistics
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


def load_models(sweep: Sweep, runs: pd.DataFrame, cache: Path, notes: list[str]) -> dict[str, Loaded]:
    """One loaded network per model label (its first seed), keyed by label; missing checkpoints are noted."""
    from bevbench.data.datamodule import camera_names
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
        out[label] = Loaded(module, camera_names(cfg.loader), (int(cfg.loader.image_height), int(cfg.loader.image_width)), float(cfg.train.threshold),
                            tuple(cfg.bev.channels))
    return out


def _datasets(data_dir: Path, town: str, route: int, models: dict[str, Loaded]):
    from bevbench.data.dataset import RouteDataset

    cache: dict[tuple, Any] = {}
    for m in models.values():
        key = (tuple(m.cameras), m.image_size, tuple(m.channels))
        if key not in cache:
            cache[key] = RouteDataset(data_dir, town, route, m.cameras, m.image_size, channels=list(m.channels))
    return cache


def run_inference(models: dict[str, Loaded], data_dir: Path, town: str, route: int, frame: int) -> dict[str, Any]:
    """Each model's prediction {0,1} [C,h,w] on one frame (C = its ``bev.channels``; ``pred_channels`` names them),
    its per-frame IoU per channel, and the frame's raw inputs (``gt`` of every channel some model predicts,
    ``channels`` naming them)."""
    import torch

    from bevbench.data.dataset import collate_batch
    from bevbench.training.metrics import per_frame_iou

    datasets = _datasets(data_dir, town, route, models)
    preds, ious, pred_channels = {}, {}, {}
    headings = {**T.IOU_COLUMNS, **T.EXTRA_IOU_COLUMNS}
    for label, m in models.items():
        ds = datasets[(tuple(m.cameras), m.image_size, tuple(m.channels))]
        batch = collate_batch([ds[ds.frames.index(frame)]])
        with torch.inference_mode():
            probs = torch.sigmoid(m.module(batch).float())  # [1,C,h,w]
        preds[label] = (probs[0] > m.threshold).numpy().astype(np.uint8)  # [C,h,w]
        pred_channels[label] = list(m.channels)
        iou = per_frame_iou(probs, batch["bev"], m.threshold)[0].tolist()  # [C] in m.channels order
        ious[label] = {h: iou[m.channels.index(k)] for h, k in headings.items() if k in m.channels}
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
    }


def measure_speed(models: dict[str, Loaded], data_dir: Path, town: str, route: int, frames: int = 5) -> tuple[dict[str, int], dict[str, float]]:
    """Parameters and frames/s at batch 1 per model: one warm-up, then the median time of ``frames`` forwards
    on consecutive frames of the route (data loading excluded; CPU threads as torch is set up)."""
    import torch

    from bevbench.data.dataset import collate_batch

    datasets = _datasets(data_dir, town, route, models)
    params, fps = {}, {}
    for label, m in models.items():
        ds = datasets[(tuple(m.cameras), m.image_size, tuple(m.channels))]
        n = min(frames, len(ds))
        batches = [collate_batch([ds[i]]) for i in range(n)]
        params[label] = int(sum(p.numel() for p in m.module.net.parameters()))
        times = []
        with torch.inference_mode():
            m.module(batches[0])  # warm-up
            for b in batches:
                t0 = time.perf_counter()
                m.module(b)
                times.append(time.perf_counter() - t0)
        fps[label] = 1.0 / statistics.median(times)
    return params, fps
