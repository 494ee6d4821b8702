"""Cost of the dataset-level IoU update (``BevIoU``) against torchmetrics' ``MultilabelJaccardIndex``, the class
it replaced, measured in one process on the same batches.

    python benchmarks/metrics.py [--preset quick] [--batch 8] [--repeats 30] --out reports/benchmarks/metrics.json

A robustness run updates one metric per model, instance and pass on every batch: about 330 updates per batch
for the six quick models on the whole catalogue. The batch is ``--batch`` frames of the preset's BEV grid and channels, random
probabilities and targets at 30 % positives. Each metric is timed ``--repeats`` updates, three rounds
interleaved; the figure is the best round (the machine is shared).

JSON keys: ``cpu_ms_per_update`` and ``wall_ms_per_update`` per metric (``bev_iou``, ``torchmetrics_jaccard``
with its default ``validate_args=True``, and without: ``torchmetrics_jaccard_no_validation``), ``speedup_cpu``
(torchmetrics with validation / BevIoU), ``equal`` (both give the same IoUs to the bit), ``shape``, ``threads``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)

    import torch
    from torchmetrics.classification import MultilabelJaccardIndex

    from bevbench.config import resolve
    from bevbench.training.metrics import BevIoU

    torch.set_num_threads(args.threads)
    cfg = resolve(args.preset)
    shape = (args.batch, len(cfg.bev.channels), cfg.bev.height, cfg.bev.width)
    g = torch.Generator().manual_seed(0)
    probs = torch.rand(shape, generator=g)
    target = (torch.rand(shape, generator=g) > 0.7).float()
    n = len(cfg.bev.channels)
    metrics = {
        "bev_iou": (BevIoU(0.5, cfg.bev.channels), target),
        "torchmetrics_jaccard": (MultilabelJaccardIndex(num_labels=n, average=None, threshold=0.5), target.long()),
        "torchmetrics_jaccard_no_validation": (
            MultilabelJaccardIndex(num_labels=n, average=None, threshold=0.5, validate_args=False), target.long()),
    }
    cpu = {k: [] for k in metrics}
    wall = {k: [] for k in metrics}
    for _ in range(3):
        for name, (metric, tgt) in metrics.items():
            metric.reset()
            metric.update(probs, tgt)  # warm-up
            w, c = time.perf_counter(), time.process_time()
            for _ in range(args.repeats):
                metric.update(probs, tgt)
            cpu[name].append((time.process_time() - c) / args.repeats * 1e3)
            wall[name].append((time.perf_counter() - w) / args.repeats * 1e3)
    ours = metrics["bev_iou"][0].compute()
    ref = metrics["torchmetrics_jaccard"][0].compute()
    out = {
        "preset": args.preset,
        "shape": list(shape),
        "threads": torch.get_num_threads(),
        "repeats": args.repeats,
        "cpu_ms_per_update": {k: round(min(v), 3) for k, v in cpu.items()},
        "wall_ms_per_update": {k: round(min(v), 3) for k, v in wall.items()},
        "speedup_cpu": round(min(cpu["torchmetrics_jaccard"]) / min(cpu["bev_iou"]), 2),
        "equal": [ours[f"iou_{c}"].item() for c in cfg.bev.channels] == ref.tolist(),
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.machine(), "torch": torch.__version__,
                    "load_avg_1min": round(os.getloadavg()[0], 2)},
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2, sort_keys=True) + "\n")
    print(json.dumps({k: out[k] for k in ("cpu_ms_per_update", "speedup_cpu", "equal")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
