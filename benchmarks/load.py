"""Loader throughput: samples/s of the training DataLoader (augmented, shuffled) at a preset.

    python benchmarks/load.py --preset paper --out reports/benchmarks/load.json [--data DIR] [--workers 2]

Without ``--data`` it writes a paper-sized synthetic dataset (``--frames`` frames over the preset's training
routes, realistic noise JPEGs ~14 KB) into a temp dir. It times ``--epochs`` epochs of the training loader after
one warm-up epoch (persistent workers, so worker start-up is excluded) and the evaluation loader (no
augmentation) likewise. With ``--step`` (default on) it also times the real CPU training step of the preset's
model (BevModule forward, loss, backward, AdamW) on one loader batch, and ``loader_vs_step`` is how many times
faster the loader delivers samples than that step consumes them.

On a dataset with checksums (``checksums.csv``; the synthetic one has them) the evaluation loader is timed a
second time with ``loader.verify`` on (every file read compared with its CRC32): ``verify_eval_samples_per_s``
and ``verify_eval_cpu_ms_per_sample`` beside ``eval_*`` give the cost of verification (None without checksums).

JSON keys: samples_per_s, workers, eval_samples_per_s, first_batch_s, cpu_ms_per_sample (main + workers),
cpu_bound_samples_per_s (min(cores, workers + 1) x 1000 / cpu_ms_per_sample: the rate on idle cores), batch_size, frames, cameras,
image_size, bev_size, augment, jpeg_kb_mean, step_model, step_samples_per_s, loader_vs_step, cpu_count, load_avg_1min_before/after, preset, data.
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a live process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _time_loader(loader, epochs: int) -> dict:
    """Time ``epochs`` epochs after a warm-up epoch (persistent workers are started by then).

    Returns first-batch seconds, steady samples/s, samples timed and CPU milliseconds per sample of the main
    process plus its workers (a figure that other load on the machine changes much less than samples/s).
    """
    t0 = time.perf_counter()
    it = iter(loader)
    next(it)
    first = time.perf_counter() - t0
    for _ in it:  # rest of the warm-up epoch
        pass
    workers = getattr(getattr(loader, "_iterator", None), "_workers", []) or []
    pids = [w.pid for w in workers]
    cpu0 = time.process_time() + sum(_proc_cpu_s(p) for p in pids)
    n = 0
    t0 = time.perf_counter()
    for _ in range(epochs):
        for batch in loader:
            n += batch["images"].shape[0]
    wall = time.perf_counter() - t0
    cpu = time.process_time() + sum(_proc_cpu_s(p) for p in pids) - cpu0
    return {"first_s": first, "samples_per_s": n / wall, "samples": n, "cpu_ms_per_sample": 1e3 * cpu / n}


def _time_step(cfg, batch, steps: int = 1) -> float:
    """Samples/s of the real CPU training step on one batch: BevModule forward, loss, backward, AdamW.

    One warm-up step, then the mean of ``steps`` steps (torch on all cores, as a CPU training run).
    """
    import torch

    from bevbench.training.module import BevModule

    module = BevModule(cfg.to_dict())
    module.train()
    opt = torch.optim.AdamW(module.parameters(), lr=cfg.train.lr)
    B = batch["images"].shape[0]
    times = []
    for _ in range(steps + 1):
        t0 = time.perf_counter()
        logits = module(batch)  # [B,3,h,w]
        loss, _ = module.loss_fn(logits, batch["bev"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return B / (sum(times[1:]) / steps)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="paper")
    p.add_argument("--data", default=None, help="dataset folder (default: write a synthetic one to a temp dir)")
    p.add_argument("--out", default="reports/benchmarks/load.json")
    p.add_argument("--workers", type=int, default=None, help="DataLoader workers (default: the preset's loader.workers)")
    p.add_argument("--frames", type=int, default=600, help="frames of the synthetic dataset")
    p.add_argument("--epochs", type=int, default=2, help="timed epochs after the warm-up epoch")
    p.add_argument("--step", action=argparse.BooleanOptionalAction, default=True, help="also time the CPU training step of the preset model")
    p.add_argument("--set", action="append", default=[], help="config override key=value (repeatable)")
    args = p.parse_args(argv)

    import torch

    from bevbench.config import parse_route_list, parse_set_args, resolve
    from bevbench.data.datamodule import BevDataModule
    from bevbench.data.synthetic import write_synthetic_dataset

    overrides = parse_set_args(args.set)
    if args.workers is not None:
        overrides["loader.workers"] = args.workers
    cfg = resolve(args.preset, overrides)
    tmp = None
    if args.data:
        data = Path(args.data)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="bevbench-load-")
        data = Path(tmp.name)
        routes = parse_route_list(cfg.loader.train)
        val = parse_route_list(cfg.loader.val)
        per_route = max(1, args.frames // len(routes))
        t0 = time.perf_counter()
        write_synthetic_dataset(data, routes, per_route, rig=cfg.rig, bev=cfg.bev, segments=["straight"] * 6 + ["turn", "junction"])
        write_synthetic_dataset(data, val, per_route, rig=cfg.rig, bev=cfg.bev, seed=1)  # manifest rewritten, same grid
        print(f"wrote {per_route * (len(routes) + len(val))} synthetic frames to {data} in {time.perf_counter() - t0:.1f} s")

    load_before = os.getloadavg()[0]  # other processes on the machine make the figures pessimistic
    dm = BevDataModule(cfg, data)
    dm.setup("fit")
    train_ds = dm.split_dataset(cfg.loader.train, train=True)
    jpgs = [f for f in (data / train_ds.routes[0].rdir.relative_to(data) / "images").rglob("*.jpg")]
    jpeg_kb = sum(f.stat().st_size for f in jpgs) / max(1, len(jpgs)) / 1024

    train_loader = dm.train_dataloader()
    tr = _time_loader(train_loader, args.epochs)
    sps = tr["samples_per_s"]
    print(f"train loader: {sps:.1f} samples/s over {tr['samples']} samples ({cfg.loader.workers} workers), "
          f"first batch {tr['first_s']:.2f} s, {tr['cpu_ms_per_sample']:.2f} CPU ms/sample")
    eval_loader = dm.dataloader_for(cfg.loader.train, train=False)
    ev = _time_loader(eval_loader, args.epochs)
    print(f"eval loader:  {ev['samples_per_s']:.1f} samples/s over {ev['samples']} samples, {ev['cpu_ms_per_sample']:.2f} CPU ms/sample")
    vf = None
    from bevbench.data.format import CHECKSUMS

    if all((r.rdir / CHECKSUMS).is_file() for r in train_ds.routes):  # the same loader again, every read verified
        vdm = BevDataModule(resolve(args.preset, {**overrides, "loader.verify": True}), data)
        verify_loader = vdm.dataloader_for(cfg.loader.train, train=False)
        vf = _time_loader(verify_loader, args.epochs)
        print(f"eval loader, loader.verify on: {vf['samples_per_s']:.1f} samples/s, {vf['cpu_ms_per_sample']:.2f} CPU ms/sample")
        del verify_loader
    cores = min(os.cpu_count() or 1, int(cfg.loader.workers) + 1)

    del train_loader, eval_loader  # stop the persistent workers before timing the model
    gc.collect()

    step_sps = None
    if args.step:
        from bevbench.data.dataset import collate_batch, finalize_batch

        eval_ds = dm.split_dataset(cfg.loader.train, train=False)
        batch = finalize_batch(collate_batch([eval_ds[i] for i in range(min(cfg.loader.batch_size, len(eval_ds)))]))
        torch.set_num_threads(os.cpu_count() or 1)
        step_sps = _time_step(cfg, batch)
        print(f"CPU training step ({cfg.model.name}): {step_sps:.2f} samples/s -> loader is {sps / step_sps:.0f}x faster")

    result = {
        "samples_per_s": round(sps, 1),
        "workers": int(cfg.loader.workers),
        "eval_samples_per_s": round(ev["samples_per_s"], 1),
        "first_batch_s": round(tr["first_s"], 3),
        "samples_timed": tr["samples"],
        "cpu_ms_per_sample": round(tr["cpu_ms_per_sample"], 3),
        "eval_cpu_ms_per_sample": round(ev["cpu_ms_per_sample"], 3),
        "verify_eval_samples_per_s": round(vf["samples_per_s"], 1) if vf else None,
        "verify_eval_cpu_ms_per_sample": round(vf["cpu_ms_per_sample"], 3) if vf else None,
        # what the measured CPU cost per sample allows on this many otherwise idle cores (main + workers)
        "cpu_bound_samples_per_s": round(cores * 1e3 / tr["cpu_ms_per_sample"], 1),
        "batch_size": cfg.loader.batch_size,
        "frames": len(train_ds),
        "cameras": dm.cameras,
        "image_size": list(dm.image_size),
        "bev_size": [cfg.bev.height, cfg.bev.width],
        "augment": bool(cfg.loader.augment),
        "jpeg_kb_mean": round(jpeg_kb, 1),
        "step_model": cfg.model.name if step_sps else None,
        "step_samples_per_s": round(step_sps, 3) if step_sps else None,
        "loader_vs_step": round(sps / step_sps, 1) if step_sps else None,
        "cpu_count": os.cpu_count(),
        "load_avg_1min_before": round(load_before, 2),
        "load_avg_1min_after": round(os.getloadavg()[0], 2),
        "preset": args.preset,
        "data": str(args.data) if args.data else "synthetic",
    }
    from bevbench.data.format import atomic_write_json

    atomic_write_json(args.out, result)
    print(json.dumps(result))
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
