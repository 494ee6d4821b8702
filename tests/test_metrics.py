"""IoU metrics: dataset-level IoU (equal to torchmetrics' Jaccard), per-frame IoU (NaN for empty-vs-empty), the frame table, the
threshold-grid IoU curve and the IoU-maximising threshold selection."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torchmetrics.functional.classification import multilabel_jaccard_index

from bevbench.training.metrics import (
    FRAME_COLUMNS,
    BevIoU,
    FrameIoUTable,
    ThresholdGridIoU,
    curve_frame,
    per_frame_iou,
    select_thresholds,
    summarise_frames,
)


def _pair(seed=0, shape=(4, 3, 12, 12)):
    g = torch.Generator().manual_seed(seed)
    probs = torch.rand(shape, generator=g)
    target = (torch.rand(shape, generator=g) > 0.6).float()
    return probs, target


def test_dataset_iou_is_pooled_over_batches():
    metric = BevIoU(0.5)
    probs, target = _pair()
    metric.update(probs[:2], target[:2])
    metric.update(probs[2:], target[2:])
    got = metric.compute()
    pred = probs > 0.5
    for i, name in enumerate(("road", "lane", "route")):
        inter = (pred[:, i] & (target[:, i] > 0)).sum()
        union = (pred[:, i] | (target[:, i] > 0)).sum()
        assert math.isclose(float(got[f"iou_{name}"]), float(inter / union), rel_tol=1e-6)
    metric.reset()
    metric.update(target, target)
    assert all(float(v) == 1.0 for v in metric.compute().values())


def test_dataset_iou_equals_torchmetrics_jaccard_to_the_bit():
    from torchmetrics.classification import MultilabelJaccardIndex

    ref = MultilabelJaccardIndex(num_labels=3, average=None, threshold=0.4, validate_args=False)  # same maths, 2.5x faster
    metric = BevIoU(0.4)
    g = torch.Generator().manual_seed(5)
    for _ in range(3):  # counts past 2^24 per channel: float32 rounding has to match too
        probs = torch.rand(12, 3, 768, 768, generator=g)
        probs[:, 1] *= 0.3  # lane: few predictions
        target = (torch.rand(12, 3, 768, 768, generator=g) > 0.7).float()
        target[:, 2] = 0  # route: no positives ...
        probs[:, 2] = torch.where(probs[:, 2] > 0.4, 0.0, probs[:, 2])  # ... and none predicted: union 0 -> 0
        ref.update(probs, target.long())
        metric.update(probs, target)
    assert int(metric.tp.sum() + metric.fp.sum() + metric.fn.sum()) > 2**24
    got = metric.compute()
    want = ref.compute()  # [3]
    assert [got[f"iou_{c}"].item() for c in ("road", "lane", "route")] == want.tolist() and want[2].item() == 0.0
    assert got["iou_road"].dtype == want.dtype == torch.float32


def test_dataset_iou_refuses_non_binary_targets_and_non_probabilities():
    metric = BevIoU(0.5)
    probs, target = _pair()
    with pytest.raises(ValueError, match="0 or 1"):
        metric.update(probs, target * 2)
    with pytest.raises(ValueError, match=r"outside \[0, 1\]"):
        metric.update(probs * 3 - 1, target)  # logits, not probabilities
    bad = probs.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        metric.update(bad, target)
    with pytest.raises(ValueError, match=r"\[B,3,h,w\]"):
        metric.update(probs[:, :2], target[:, :2])


def test_per_frame_iou_matches_torchmetrics_per_frame():
    probs, target = _pair(1)
    ious = per_frame_iou(probs, target, 0.5)
    assert ious.shape == (4, 3)
    for b in range(4):
        ref = multilabel_jaccard_index(probs[b : b + 1], target[b : b + 1].long(), num_labels=3, average=None, threshold=0.5)
        assert torch.allclose(ious[b], ref.float(), atol=1e-6)


def test_per_frame_iou_empty_vs_empty_is_nan():
    probs = torch.zeros(2, 3, 8, 8)
    target = torch.zeros(2, 3, 8, 8)
    target[1, 0, :4] = 1  # frame 1 has road, predicted nothing -> 0
    ious = per_frame_iou(probs, target)
    assert torch.isnan(ious[0]).all()
    assert ious[1, 0] == 0 and torch.isnan(ious[1, 1:]).all()


def test_frame_table_and_summary():
    table = FrameIoUTable()
    batch = {"town": ["Town02", "Town02"], "route": torch.tensor([3, 3]), "frame": [5, 1], "segment": ["turn", "straight"]}
    table.add(batch, torch.tensor([[0.5, float("nan"), 1.0], [0.7, 0.2, 0.0]]))
    df = table.frame()
    assert tuple(df.columns) == FRAME_COLUMNS
    assert list(df["frame"]) == [1, 5]  # sorted
    assert df["route"].dtype == np.int64
    s = summarise_frames(df)
    assert s["frames"] == 2
    assert math.isclose(s["frame_mean_iou_road"], 0.6, rel_tol=1e-6)
    assert math.isclose(s["frame_mean_iou_lane"], 0.2, rel_tol=1e-6)  # NaN frame skipped
    assert s["by_segment"]["turn"]["frames"] == 1


GRID = [round(0.05 * i, 2) for i in range(1, 20)]


def test_threshold_grid_iou_matches_torchmetrics_at_every_threshold():
    probs, target = _pair(2, shape=(6, 3, 10, 10))
    metric = ThresholdGridIoU(GRID)
    metric.update(probs[:4], target[:4])
    metric.update(probs[4:], target[4:])
    curve = metric.compute()
    assert curve.shape == (len(GRID), 3)
    for k, t in enumerate(GRID):  # same convention (prob > t) and pooling as the fixed-threshold headline
        ref = multilabel_jaccard_index(probs, target.long(), num_labels=3, average=None, threshold=t)
        assert torch.allclose(curve[k].float(), ref, atol=1e-6), t
    metric.reset()
    assert metric.intersection.sum() == 0 and metric.union.sum() == 0


def test_select_thresholds_picks_the_iou_maximising_grid_value():
    # road: positives at 0.62, negatives at 0.58 -> only t = 0.60 separates them (IoU 1)
    # lane: positives at 0.22, negatives at 0.18 -> only t = 0.20; route: no pixels at all -> fallback
    probs = torch.zeros(2, 3, 4, 4)
    target = torch.zeros(2, 3, 4, 4)
    target[:, 0, :2] = 1
    probs[:, 0] = torch.where(target[:, 0] > 0, 0.62, 0.58)
    target[:, 1, :, :1] = 1
    probs[:, 1] = torch.where(target[:, 1] > 0, 0.22, 0.18)
    probs[:, 2] = 0.01  # below every threshold, and no route pixels: IoU undefined everywhere
    metric = ThresholdGridIoU(GRID)
    metric.update(probs, target)
    curve = metric.compute()
    assert float(curve[GRID.index(0.6), 0]) == 1.0 and float(curve[GRID.index(0.55), 0]) < 1.0
    assert torch.isnan(curve[:, 2]).all()
    assert select_thresholds(curve, GRID, fallback=0.5) == [0.6, 0.2, 0.5]
    # random case against brute force; ties go to the lowest threshold
    probs, target = _pair(5, shape=(3, 3, 16, 16))
    metric.reset()
    metric.update(probs, target)
    chosen = select_thresholds(metric.compute(), GRID)
    for c in range(3):
        ious = [float(((probs[:, c] > t) & (target[:, c] > 0)).sum() / ((probs[:, c] > t) | (target[:, c] > 0)).sum()) for t in GRID]
        assert chosen[c] == GRID[int(np.argmax(ious))]
    flat = np.full((len(GRID), 3), 0.3)
    assert select_thresholds(flat, GRID) == [0.05, 0.05, 0.05]


def test_curve_frame_and_bad_grid():
    df = curve_frame(np.zeros((len(GRID), 3)), GRID)
    assert list(df.columns) == ["threshold", "road", "lane", "route"] and df["threshold"].tolist() == GRID
    for bad in ([], [0.5, 0.4], [0.0, 0.5], [0.5, 1.0]):
        with pytest.raises(ValueError, match="threshold grid"):
            ThresholdGridIoU(bad)
