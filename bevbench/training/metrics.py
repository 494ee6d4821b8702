"""IoU metrics: dataset-level per channel (torchmetrics) and per-frame per channel (for Table 1 / Figure 7).

* Dataset level: :class:`BevIoU` (a torchmetrics ``Metric`` with explicit sum-reduced state, equal to
  ``torchmetrics.classification.MultilabelJaccardIndex(num_labels=C, average=None, threshold)`` at a sixth of its
  update cost): intersections and unions are summed over every pixel of every frame of the split, then divided
  once per channel. Logged as ``{split}/iou_<channel>`` for every channel of ``bev.channels``
  (``{split}/iou_road``, ``{split}/iou_lane``, ``{split}/iou_route``, and ``iou_vehicle`` / ``iou_pedestrian``).
* Per frame: :func:`per_frame_iou` divides each frame's own intersection by its own union. A frame whose
  channel is empty in both target and prediction (union 0) has an **undefined IoU: NaN**, so that averages over
  frames (``nanmean``) and the per-frame distributions skip it instead of counting a trivial 1 (or 0).
* Threshold grid: :class:`ThresholdGridIoU` (a torchmetrics ``Metric`` with explicit sum-reduced state:
  intersections and unions ``[T, C]`` at each of T thresholds) gives the dataset-level IoU curve per channel;
  :func:`select_thresholds` picks each channel's IoU-maximising grid threshold (on the validation split only).
"""
from __future__ import annotations

from typing import Any, Iterable

import numpy as np
import pandas as pd
import torch
from torchmetrics import Metric

from bevbench.data.format import CHANNELS

#: Columns of the per-frame IoU table (parquet) of the study's three channels, in order (:func:`frame_columns`).
FRAME_COLUMNS = ("town", "route", "frame", "segment") + tuple(f"iou_{c}" for c in CHANNELS)


def frame_columns(channels=CHANNELS) -> tuple[str, ...]:
    """Columns of the per-frame IoU table for ``channels``: town, route, frame, segment, ``iou_<channel>`` ..."""
    return ("town", "route", "frame", "segment") + tuple(f"iou_{c}" for c in channels)


class BevIoU(Metric):
    """Dataset-level IoU per channel over BEV predictions ``[B,C,h,w]`` (probabilities) and targets {0,1}.

    State: per channel the int64 pixel counts ``tp``, ``fp``, ``fn`` of ``prob > threshold`` against the target,
    summed over batches and, under DDP, over processes. ``compute()`` is torchmetrics'
    ``MultilabelJaccardIndex(num_labels=C, average=None, threshold)`` to the bit (same float32 arithmetic,
    ``tp / (tp + fp + fn)`` and 0 where the union is empty; test), which this class wrapped before: that one
    checks its inputs with ``torch.unique`` and builds a confusion matrix with ``bincount`` on every update: 32 ms
    per batch of 8 frames at 3 x 192 x 192 on one CPU thread against 5 ms here (``benchmarks/metrics.py``), and the
    robustness command makes about 330 updates per batch (one per model, instance and pass of the quick sweep's
    catalogue): 0.8 CPU-s per frame less for the whole catalogue (quick, 8 frames, one process, bf16, interleaved
    with the old class in one process: 100.7 -> 93.7 and 113.1 -> 106.7 CPU-s, the same IoUs). Inputs are checked
    here too, cheaply: probabilities outside [0, 1] (NaN included: a diverged training run stops here; torchmetrics
    would have applied a sigmoid to the whole batch) and targets other than 0 and 1 raise ``ValueError``.
    """

    full_state_update = False

    def __init__(self, threshold: float = 0.5, channels=CHANNELS):
        super().__init__()
        self.channels = tuple(channels)
        self.threshold = float(threshold)
        for name in ("tp", "fp", "fn"):
            self.add_state(name, torch.zeros(len(self.channels), dtype=torch.int64), dist_reduce_fx="sum")

    def update(self, probs: torch.Tensor, target: torch.Tensor) -> None:
        """Accumulate one batch: probs ``[B,C,h,w]`` in [0,1], target ``[B,C,h,w]`` {0,1}."""
        probs, target = probs.detach().float(), target.detach()
        if probs.shape != target.shape or probs.shape[1] != len(self.channels):
            raise ValueError(f"probs {tuple(probs.shape)} and target {tuple(target.shape)} must both be [B,{len(self.channels)},h,w]")
        if not bool(((probs >= 0) & (probs <= 1)).all()):
            raise ValueError("BEV probabilities outside [0, 1] (or NaN)")
        tgt = target == 1  # [B,C,h,w] bool
        if bool((tgt != (target != 0)).any()):
            raise ValueError("BEV targets must be 0 or 1")
        self.update_counts(probs > self.threshold, tgt, tgt.sum(dim=(0, 2, 3)))

    def update_counts(self, pred: torch.Tensor, tgt: torch.Tensor, positives: torch.Tensor) -> None:
        """Accumulate one batch from checked inputs: ``pred`` [B,C,h,w] bool (probability > threshold), ``tgt``
        [B,C,h,w] bool targets and their per-channel count ``positives`` [C]. For a caller that scores many
        predictions against the same targets (the robustness passes: one update per model instance) and so
        checks and counts them once; :meth:`update` is this after its checks."""
        tp = (pred & tgt).sum(dim=(0, 2, 3))  # [C]
        self.tp += tp
        self.fp += pred.sum(dim=(0, 2, 3)) - tp
        self.fn += positives - tp

    def compute(self) -> dict[str, torch.Tensor]:
        """``{"iou_road": t, "iou_lane": t, "iou_route": t, ...}`` (0-d float32 tensors, one per channel) since ``reset``."""
        tp, fp, fn = self.tp.float(), self.fp.float(), self.fn.float()  # float32 first, as torchmetrics' confmat.float()
        union = tp + fp + fn  # [C]
        values = torch.where(union != 0, tp / union, torch.zeros((), dtype=tp.dtype))  # [C]
        return {f"iou_{c}": values[i] for i, c in enumerate(self.channels)}


class EpochMean(Metric):
    """The sample-weighted mean of a vector of K values over an epoch (a split's loss and its per-channel parts).

    State: ``total [K]`` (sum of value x weight) and ``weight`` (sum of weights), float64, sum-reduced over DDP
    processes when :meth:`compute` runs (once per epoch, on every rank in the same order: the module's epoch-end
    hooks), so the logged mean is over the whole split, not rank 0's share. The same as Lightning's
    ``on_epoch=True`` mean weighted by ``batch_size`` in one process.
    """

    full_state_update = False

    def __init__(self, size: int):
        super().__init__()
        self.add_state("total", torch.zeros(int(size), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("weight", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, values: torch.Tensor, weight: float) -> None:
        """``values [K]`` of one batch, weighted by ``weight`` (its sample count)."""
        self.total += values.detach().to(torch.float64).reshape(-1) * float(weight)
        self.weight += float(weight)

    def compute(self) -> torch.Tensor:
        """The mean ``[K]`` (float32; NaN before any update)."""
        return (self.total / self.weight).float()


class ThresholdGridIoU(Metric):
    """Dataset-level IoU per channel at every threshold of a fixed grid (``prob > t``, as torchmetrics' Jaccard).

    State: ``intersection`` and ``union`` ``[T, C]`` (int64 pixel counts, summed over batches and, under DDP, over
    processes); ``compute()`` -> IoU ``[T, C]`` float64, NaN where a channel's union is 0 at that threshold.
    """

    full_state_update = False

    def __init__(self, thresholds: Iterable[float], num_channels: int = len(CHANNELS)):
        super().__init__()
        grid = [float(t) for t in thresholds]
        if not grid or any(not 0.0 < t < 1.0 for t in grid) or any(b <= a for a, b in zip(grid, grid[1:])):
            raise ValueError(f"threshold grid must be increasing values in (0, 1), got {grid}")
        self.thresholds = grid
        shape = (len(grid), int(num_channels))
        self.add_state("intersection", torch.zeros(shape, dtype=torch.int64), dist_reduce_fx="sum")
        self.add_state("union", torch.zeros(shape, dtype=torch.int64), dist_reduce_fx="sum")

    def update(self, probs: torch.Tensor, target: torch.Tensor) -> None:
        """probs ``[B,C,h,w]`` in [0,1], target ``[B,C,h,w]`` {0,1}."""
        probs = probs.detach()
        tgt = target.detach() > 0.5  # [B,C,h,w] bool
        for k, t in enumerate(self.thresholds):
            pred = probs > t  # [B,C,h,w] bool
            self.intersection[k] += (pred & tgt).sum(dim=(0, 2, 3))  # [C]
            self.union[k] += (pred | tgt).sum(dim=(0, 2, 3))  # [C]

    def compute(self) -> torch.Tensor:
        """IoU ``[T, C]`` (float64; NaN where the union is 0)."""
        return self.intersection.double() / self.union.double()  # [T,C]; 0/0 -> NaN


def select_thresholds(curve: torch.Tensor | np.ndarray, grid: Iterable[float], fallback: float = 0.5) -> list[float]:
    """Per channel, the grid threshold of highest IoU in ``curve [T, C]`` (the lowest one on ties); a channel
    whose IoU is NaN at every threshold (no positives and no predictions) keeps ``fallback``."""
    values = np.asarray(curve, dtype=np.float64)  # [T,C]
    grid = [float(t) for t in grid]
    if values.ndim != 2 or values.shape[0] != len(grid):
        raise ValueError(f"curve of shape {values.shape} does not match a grid of {len(grid)} thresholds")
    out = []
    for c in range(values.shape[1]):
        col = values[:, c]
        out.append(fallback if np.isnan(col).all() else grid[int(np.nanargmax(col))])
    return out


def curve_frame(curve: torch.Tensor | np.ndarray, grid: Iterable[float], channels=None) -> pd.DataFrame:
    """The IoU-vs-threshold table: columns ``threshold`` then one per channel (``channels``, default road, lane,
    route), one row per grid threshold."""
    values = np.asarray(curve, dtype=np.float64)  # [T,C]
    names = list(channels) if channels is not None else list(CHANNELS[: values.shape[1]])
    df = pd.DataFrame(values, columns=names)
    df.insert(0, "threshold", [float(t) for t in grid])
    return df


def per_frame_iou(probs: torch.Tensor, target: torch.Tensor, threshold: float = 0.5) -> torch.Tensor:
    """IoU of each frame and channel: probs ``[B,C,h,w]``, target ``[B,C,h,w]`` -> ``[B,C]`` float, NaN where union 0.

    A pixel is predicted positive when ``prob > threshold`` (as torchmetrics' multilabel threshold).
    """
    pred = probs.detach() > threshold  # [B,C,h,w] bool
    tgt = target.detach() > 0.5  # [B,C,h,w] bool
    inter = (pred & tgt).sum(dim=(2, 3)).double()  # [B,C]
    union = (pred | tgt).sum(dim=(2, 3)).double()  # [B,C]
    iou = inter / union  # [B,C]; 0/0 -> NaN
    return iou.float()


def _as_list(value: Any, n: int) -> list:
    if isinstance(value, torch.Tensor):
        value = value.tolist()
    if isinstance(value, (str, int, np.integer)):
        value = [value] * n
    return list(value)


class FrameIoUTable:
    """Collects one row per evaluated frame (:func:`frame_columns` of ``channels``) and turns them into a DataFrame."""

    def __init__(self, channels=CHANNELS) -> None:
        self.channels = tuple(channels)
        self.rows: list[dict[str, Any]] = []

    def add(self, batch: dict[str, Any], ious: torch.Tensor) -> None:
        """Add a batch's frames: ``ious [B,C]`` from :func:`per_frame_iou`; ids from batch town/route/frame/segment."""
        n = ious.shape[0]
        town, route = _as_list(batch["town"], n), _as_list(batch["route"], n)
        frame, segment = _as_list(batch["frame"], n), _as_list(batch["segment"], n)
        values = ious.cpu().numpy()
        for i in range(n):
            row = {"town": str(town[i]), "route": int(route[i]), "frame": int(frame[i]), "segment": str(segment[i])}
            row.update({f"iou_{c}": float(values[i, j]) for j, c in enumerate(self.channels)})
            self.rows.append(row)

    def extend(self, rows: Iterable[dict[str, Any]]) -> None:
        self.rows.extend(rows)

    def frame(self) -> pd.DataFrame:
        """All rows as a DataFrame (columns :func:`frame_columns`), sorted by town, route, frame."""
        df = pd.DataFrame(self.rows, columns=list(frame_columns(self.channels)))
        df = df.astype({"town": str, "route": "int64", "frame": "int64", "segment": str})
        return df.sort_values(["town", "route", "frame"], kind="stable").reset_index(drop=True)

    def __len__(self) -> int:
        return len(self.rows)


def summarise_frames(df: pd.DataFrame) -> dict[str, Any]:
    """Per-frame IoU summary: NaN-skipping mean per channel (every ``iou_*`` column) overall and per segment, and
    frame counts."""
    cols = [c for c in df.columns if str(c).startswith("iou_")]
    out: dict[str, Any] = {"frames": int(len(df))}
    for col in cols:
        out[f"frame_mean_{col}"] = float(np.nanmean(df[col])) if df[col].notna().any() else float("nan")
    by_segment = {}
    for seg, part in df.groupby("segment", sort=True):
        by_segment[str(seg)] = {"frames": int(len(part)), **{col: float(part[col].mean(skipna=True)) for col in cols}}
    out["by_segment"] = by_segment
    return out
