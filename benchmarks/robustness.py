"""Runtime of the robustness benchmark: the whole catalogue for the six models of a sweep on 2 CPU cores.

    python benchmarks/robustness.py [--preset quick] [--grid study|extended] [--frames 16] [--project-frames 300] \\
        [--workers 2] [--threads 1] [--corruptions NAME ...] [--no-fold] [--precision bf16-mixed] [--devices N] \\
        [--accelerator auto|cpu|gpu] [--engine openvino] [--encoder-batch N] \\
        [--baseline | --baseline-torch | --baseline-whole-batch | --baseline-no-attention-cache] \
        --out reports/benchmarks/robustness.json

The models of a sweep grid (``--grid``: ``study``, the preset's six: CVT 3/4 cameras and UNet 4 cameras, focal and
L1; ``extended`` adds the registry's further models, e.g. lift) are built with random weights (``model.pretrained
= none``; each keeps its backbone's image normalisation): the cost of a forward pass does not depend on the
weights, so this measures what a trained sweep costs without training one. They run over a synthetic Town02 (2 routes, ``--frames`` frames in
all, the preset's rig at 256 x 144 and its BEV grid; realistic noise JPEGs) through the same
:func:`bevbench.robustness.runner.evaluate_models` as ``bevbench robustness`` (one loader pass per image
corruption and severity, corruptions in the workers, feature cache for the CVT).

JSON keys: ``wall_s`` and ``cpu_s`` (main process + loader workers) of the run, ``setup_s`` (dataset, probes),
``per_frame_wall_s`` = (wall - setup) / frames, ``projected_wall_s`` = setup + per-frame x ``--project-frames``
(+ checkpoint loading, not measured here: about 1 s per model), ``target_s`` (900: the issue's 15 minutes) and
``meets_target``; ``passes`` (model seconds per pass), ``forward_calls``, ``backbone_cache`` hit counts, the
machine (cores, load average before and after: other processes make the figures pessimistic).

``--no-fold``, ``--precision``, ``--engine``, ``--encoder-batch``, ``--accelerator`` and ``--devices`` choose the fast
path's options as ``bevbench robustness`` does (default: folded BatchNorms, fp32, torch, 8 images per backbone call on
the CPU and the whole batch on a GPU, ``auto`` = the GPU when torch sees CUDA, 1 process or GPU).
``--baseline`` first runs the baseline (no fold, fp32, torch, the whole batch per backbone call, 1 process) in the
same process on the same data, then the chosen path, and writes both (``baseline``, ``fast``); ``--baseline-torch``
makes the baseline the chosen path on ``--engine torch``, ``--baseline-whole-batch`` the chosen path with
``--encoder-batch 0``, ``--baseline-no-attention-cache`` the chosen path without the CVT's first-scale attention
cache (``bevbench/robustness/attention.py``); either way with
``speedup_wall`` / ``speedup_cpu`` and ``max_iou_diff`` (the largest IoU difference of any model, corruption,
severity and channel between the two: the price of the fast path's numerics).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bevbench.robustness.engine import ENCODER_BATCH  # noqa: E402


def _models(preset: str, grid: str = "study"):
    """The models of the named sweep grid at the preset, random weights seeded 0 (fresh: folding is in place)."""
    import torch

    from bevbench.config import GRIDS, resolve
    from bevbench.data.datamodule import camera_names
    from bevbench.robustness.runner import LoadedModel
    from bevbench.training.module import BevModule

    entries = resolve(preset).sweep.grid if grid == "study" else GRIDS[grid]
    models = []
    for entry in entries:
        cfg = resolve(preset, {"model.name": entry["model"], "loader.cameras": entry["cameras"], "train.loss": entry["loss"],
                               "model.pretrained": "none"})
        torch.manual_seed(0)
        module = BevModule(cfg.to_dict()).eval()
        label = f"{entry['model']}-{entry['loss']}-{entry['cameras']}cam"
        models.append(LoadedModel(label, label, module, camera_names(cfg.loader), float(module.threshold)))
    return models


def measure(args, data, sel, *, fold: bool, precision: str, devices: int, engine: str = "torch",
            encoder_batch: int = 0, accelerator: str = "cpu", attention_cache: bool = True) -> tuple[dict, object]:
    """One timed run of the catalogue; returns its figures and the result rows."""
    import torch

    from bevbench.robustness.runner import evaluate_models

    t0 = time.perf_counter()
    models = _models(args.preset, args.grid)
    build_s = time.perf_counter() - t0
    kw = dict(frames=args.frames, batch_size=args.batch_size, fold=fold, precision=precision, engine=engine,
              encoder_batch=encoder_batch, attention_cache=attention_cache)
    if devices > 1:
        from bevbench.robustness.parallel import evaluate_parallel

        rows, rt, notes, n = evaluate_parallel(models, data, "Town02", sel, devices=devices, threads=args.threads,
                                               accelerator=accelerator, workers=-(-args.workers // devices), **kw)
    else:
        rows, rt, notes, n = evaluate_models(models, data, "Town02", sel, workers=args.workers,
                                             device="cuda" if accelerator == "gpu" else "cpu", **kw)
    per_frame = (rt["wall_s"] - rt["setup_s"]) / n
    projected = rt["setup_s"] + per_frame * args.project_frames
    out = {
        "fold": fold, "precision": precision, "devices": devices, "engine": engine, "encoder_batch": encoder_batch,
        "attention_cache": attention_cache, "attention_cache_hits": rt.get("attention_cache", {}),
        "accelerator": accelerator, "device_name": rt.get("device_name", "cpu"),
        "engine_setup_s": round(rt.get("engine_setup_s", 0.0), 2),
        "frames": n,
        "models": [m.label for m in models],
        "evaluations": int(len(rows)),
        "applicable_evaluations": int(rows["applicable"].sum()),
        "wall_s": round(rt["wall_s"], 2),
        "cpu_s": round(rt["cpu_s"], 2),
        "cpu_main_s": round(rt["cpu_main_s"], 2),
        "cpu_workers_s": round(rt["cpu_workers_s"], 2),
        "setup_s": round(rt["setup_s"], 2),
        "model_build_s": round(build_s, 2),
        "per_frame_wall_s": round(per_frame, 3),
        "per_frame_cpu_s": round(rt["cpu_s"] / n, 3),
        "project_frames": args.project_frames,
        "projected_wall_s": round(projected, 1),
        "projected_cpu_s": round(rt["cpu_s"] / n * args.project_frames, 1),
        "projected_wall_2cores_ideal_s": round(rt["cpu_s"] / n * args.project_frames / 2, 1),
        "target_s": 900,
        "meets_target": bool(projected <= 900),
        "forward_calls": rt["forward_calls"],
        "backbone_cache": rt["backbone_cache"],
        "passes": rt["passes"],
        "per_rank": rt.get("per_rank"),
        "torch_threads": torch.get_num_threads(),
        "notes": notes,
    }
    return out, rows


def max_iou_diff(a, b) -> float:
    """Largest |IoU| difference between two runs' rows over every model, instance, variant and channel."""
    key = ["model", "corruption", "severity", "variant"]
    cols = [c for c in a.columns if c.startswith("iou_")]
    m = a.merge(b, on=key, suffixes=("_a", "_b"))
    assert len(m) == len(a) == len(b)
    d = [(m[f"{c}_a"] - m[f"{c}_b"]).abs().max() for c in cols]
    return float(max(x for x in d if x == x)) if d else 0.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--grid", default="study", help="sweep grid of the models: study (the preset's six) or extended (+ lift)")
    ap.add_argument("--accelerator", default="auto", choices=["auto", "cpu", "gpu"],
                    help="where the forwards run (default auto: the GPU when torch sees CUDA)")
    ap.add_argument("--frames", type=int, default=16, help="frames evaluated (over 2 synthetic routes)")
    ap.add_argument("--project-frames", type=int, default=300, help="frames per split the projection is for")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as the command; 0: torch's default)")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--corruptions", nargs="+", default=None)
    ap.add_argument("--no-fold", action="store_true", help="fast path without BatchNorm folding")
    ap.add_argument("--precision", default="32-true", choices=["32-true", "bf16-mixed"])
    ap.add_argument("--devices", type=int, default=1)
    ap.add_argument("--engine", default="torch", choices=["torch", "openvino"])
    ap.add_argument("--encoder-batch", type=int, default=None,
                    help=f"images per encoder call (default {ENCODER_BATCH} on the CPU, the whole batch on a GPU, as the command; 0: all)")
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--baseline", action="store_true",
                       help="also run the baseline (no fold, fp32, torch, whole batch per backbone call, 1 process) first and compare")
    which.add_argument("--baseline-torch", action="store_true",
                       help="the baseline is the chosen path with --engine torch (same fold, precision, devices): what the engine buys")
    which.add_argument("--baseline-whole-batch", action="store_true",
                       help="the baseline is the chosen path with --encoder-batch 0: what capping the backbone's batch buys")
    which.add_argument("--baseline-no-attention-cache", action="store_true",
                       help="the baseline is the chosen path without the CVT's first-scale attention cache: what it buys")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)

    import torch

    from bevbench.config import GRIDS, resolve
    from bevbench.data.synthetic import write_synthetic_dataset
    from bevbench.robustness.catalogue import make_selection
    from bevbench.errors import BevbenchError
    from bevbench.robustness.device import resolve_accelerator

    if args.grid not in GRIDS:
        ap.error(f"--grid: unknown grid {args.grid!r}; valid: {', '.join(GRIDS)}")
    try:
        accelerator = resolve_accelerator(args.accelerator, devices=args.devices, engine=args.engine)
    except BevbenchError as exc:
        ap.error(str(exc))
    if args.encoder_batch is None:
        args.encoder_batch = ENCODER_BATCH if accelerator == "cpu" else 0
    if args.threads:
        torch.set_num_threads(args.threads)
    base = resolve(args.preset)
    load_before = os.getloadavg()[0]
    sel = make_selection(args.corruptions)
    out = {"preset": args.preset, "grid": args.grid, "corruptions": sel.corruptions, "severities": sel.severities,
           "workers": args.workers, "batch_size": args.batch_size}
    with tempfile.TemporaryDirectory(prefix="bevbench-robust-bench-") as tmp:
        per_route = math.ceil(args.frames / 2)
        data = write_synthetic_dataset(Path(tmp) / "data", [("Town02", 0), ("Town02", 1)], per_route, rig=base.rig, bev=base.bev)
        chosen = dict(fold=not args.no_fold, precision=args.precision, devices=args.devices, engine=args.engine,
                      encoder_batch=args.encoder_batch, accelerator=accelerator)
        baseline = None
        if args.baseline_torch:
            baseline = dict(chosen, engine="torch")
        elif args.baseline_whole_batch:
            baseline = dict(chosen, encoder_batch=0)
        elif args.baseline_no_attention_cache:
            baseline = dict(chosen, attention_cache=False)
        elif args.baseline:
            baseline = dict(fold=False, precision="32-true", devices=1, accelerator=accelerator)
        if baseline is not None:
            out["baseline"], rows_base = measure(args, data, sel, **baseline)
        fast, rows = measure(args, data, sel, **chosen)
    if baseline is not None:
        out["fast"] = fast
        b = out["baseline"]
        out["speedup_wall"] = round(b["wall_s"] / fast["wall_s"], 3)
        out["speedup_cpu"] = round(b["cpu_s"] / fast["cpu_s"], 3)
        out["speedup_per_frame_wall"] = round(b["per_frame_wall_s"] / fast["per_frame_wall_s"], 3)
        out["max_iou_diff"] = round(max_iou_diff(rows_base, rows), 6)
    else:
        out.update(fast)
    out["machine"] = {"cpu_count": os.cpu_count(), "platform": platform.machine(), "torch": torch.__version__,
                      "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
                      "load_avg_1min_before": round(load_before, 2), "load_avg_1min_after": round(os.getloadavg()[0], 2)}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2, sort_keys=True) + "\n")
    keys = ("frames", "wall_s", "cpu_s", "per_frame_wall_s", "per_frame_cpu_s", "projected_wall_s", "meets_target")
    for name in ("baseline", "fast") if baseline is not None else ():
        print(name, json.dumps({k: out[name][k] for k in keys}))
    if baseline is not None:
        print(json.dumps({k: out[k] for k in ("speedup_wall", "speedup_cpu", "speedup_per_frame_wall", "max_iou_diff")}))
    else:
        print(json.dumps({k: out[k] for k in keys}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
