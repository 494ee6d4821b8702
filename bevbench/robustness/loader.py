"""The loader side of a robustness run: which frames, and one dataset over every pass.

A robustness run walks the chosen frames once per pass (:mod:`bevbench.robustness.runner`); :class:`PassDataset`
serves ``(pass, frame)`` keys and applies the pass's image corruption in the loader worker
(:class:`~bevbench.robustness.ops.ImageCorruptor`), so every model sees the same corrupted frames.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from bevbench.robustness.ops import ImageCorruptor


class PassDataset(torch.utils.data.Dataset):
    """``dataset[(pass, i)]``: frame ``i`` of the pass's dataset (raw uint8), with the pass's image corruption
    applied here, i.e. in the loader worker. ``bases``: the frame datasets (clean, then each scene); ``passes``:
    the run's passes (:class:`~bevbench.robustness.runner.Pass`: ``data`` indexes ``bases``, ``kind``,
    ``corruption``, ``severity``)."""

    def __init__(self, bases: list, passes: list, cameras: list[str], seed: int):
        self.bases, self.cameras = bases, list(cameras)
        self._data = [p.data for p in passes]
        self.corruptors = [ImageCorruptor(p.corruption, p.severity, seed) if p.kind == "image" else None for p in passes]

    def __len__(self) -> int:
        return len(self.bases[0])

    def __getitem__(self, key: tuple[int, int]) -> dict[str, Any]:
        p, i = key
        sample = self.bases[self._data[p]][i]
        corrupt = self.corruptors[p]
        if corrupt is not None:
            imgs = corrupt(sample["images"].numpy(), self.cameras, sample["town"], sample["route"], sample["frame"])
            sample["images"] = torch.from_numpy(imgs)
        sample["pass"] = p
        return sample


def collate_passes(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """The dataset's collation, plus each sample's pass index (``batch["pass"]``)."""
    from bevbench.data.dataset import collate_batch

    batch = collate_batch(samples)
    batch["pass"] = [s["pass"] for s in samples]
    return batch


def worker_init(_: int) -> None:
    """One OpenCV and one torch thread per loader worker (the corruptions run there, beside the models)."""
    import cv2

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def frame_subset(n_total: int, frames: int) -> np.ndarray:
    """Indices of ``frames`` frames evenly spaced over ``n_total`` (all when ``frames`` is 0 or too many)."""
    if frames <= 0 or frames >= n_total:
        return np.arange(n_total)
    return np.unique(np.round(np.linspace(0, n_total - 1, frames)).astype(int))


def frame_ids(ds) -> list[tuple[str, int, int]]:
    """(town, route, frame) of every frame of a split dataset, in order."""
    return [(r.town, r.route_id, int(f)) for r in ds.routes for f in r.frames]
