"""Training-step time of the grid's models at a preset's sizes (CPU or GPU) and the projected time of a full run.

    python benchmarks/train.py [--preset quick] [--accelerator cpu|gpu] [--precision 32-true|bf16-mixed|16-mixed]
        [--steps 20] [--warmup 3] [--models cvt-3cam cvt-4cam unet-4cam] [--data DIR] [--out FILE.json]

    python benchmarks/train.py --preset paper --accelerator gpu        # the GPU check: a few minutes

Runs the real Lightning training loop of each model for ``--warmup`` + ``--steps`` steps: forward, the preset's
loss (``train.loss``), backward, gradient clipping, AdamW, OneCycle, and then ``--val-steps`` validation
(forward-only) batches. Per model it reports ``s_per_step`` (median wall-clock seconds of a training step; on a
GPU the device is synchronised at both ends, so the kernels are included, loading excluded),
``samples_per_s``, ``s_per_val_step`` and ``projected_hours``: the preset's whole run, ``train.epochs`` x
ceil(``generate.frames_train`` / batch) steps plus one validation pass over ``generate.frames_val`` per epoch
(paper preset: 50 epochs of 19,287 training and 2,000 validation frames).

Batches: without ``--data`` (the default) they are synthetic tensors of the preset's shapes (random images, the
preset rig's calibration, random BEV targets and trajectory), made once and reused, so the figures measure the
model and the optimiser, not the loader. That path imports only torch, torchvision, lightning, timm and
torchmetrics (numpy and the standard library besides): no mlflow, carla, albumentations, cv2 or pandas, so it runs
on a bare GPU machine (``tests/test_gpu_path.py`` checks this in an environment holding only those packages).
With ``--data`` the project's BevModule and loader (augmentation included) run on that dataset instead and
``s_per_step_with_loading`` is added.
"""
from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from synthetic_batch import synthetic_batch  # noqa: E402  (shared with the other benchmark)



def _entries() -> dict[str, tuple[str, int]]:
    """Benchmark variants: key -> (model name, cameras): every registered model at each camera count the sweep
    grids give it (4 for a model in no grid). The grid's losses do not change a step's cost much."""
    from bevbench.config import EXTENDED_GRID
    from bevbench.models import registry

    layouts: dict[str, set[int]] = {}
    for e in EXTENDED_GRID:
        layouts.setdefault(e["model"], set()).add(int(e["cameras"]))
    return {f"{m}-{n}cam": (m, n) for m in registry.names() for n in sorted(layouts.get(m, {4}))}


VARIANTS = _entries()


def _synthetic_module(cfg, n_cameras: int):
    """A LightningModule with the study's optimisation (as BevModule) around ``bevbench.models``' network."""
    import lightning as L
    import torch

    from bevbench.models import build_model
    from bevbench.training.losses import build_loss

    class SyntheticBatchModule(L.LightningModule):
        def __init__(self):
            super().__init__()
            hw = (int(cfg.loader.image_height), int(cfg.loader.image_width))
            self.net = build_model(cfg.model, cfg.bev, n_cameras, hw, init_weights=False)  # weights: speed-neutral
            if cfg.train.channels_last:
                self.net = self.net.to(memory_format=torch.channels_last)
            self.loss_fn = build_loss(cfg.train)

        def training_step(self, batch, batch_idx):
            loss, _ = self.loss_fn(self.net(batch), batch["bev"])
            return loss

        def validation_step(self, batch, batch_idx):
            self.loss_fn(self.net(batch), batch["bev"])

        def configure_optimizers(self):
            t = cfg.train
            opt = torch.optim.AdamW(self.parameters(), lr=t.lr, weight_decay=t.weight_decay)
            sched = torch.optim.lr_scheduler.OneCycleLR(
                opt, max_lr=t.lr, total_steps=int(self.trainer.estimated_stepping_batches), pct_start=t.pct_start,
                div_factor=t.div_factor, final_div_factor=t.final_div_factor, cycle_momentum=False)
            return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    return SyntheticBatchModule()


class _Repeat:
    """A map-style dataset of ``n`` copies of one ready batch (DataLoader(batch_size=None) yields it as is)."""

    def __init__(self, batch: dict, n: int):
        self.batch, self.n = batch, n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        return self.batch


def _trainer(cfg, args, callbacks, **kw):
    import lightning as L

    return L.Trainer(
        accelerator=args.accelerator, devices=1, precision=args.precision or cfg.train.precision,
        gradient_clip_val=float(cfg.train.grad_clip) if cfg.train.grad_clip > 0 else None,
        logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
        num_sanity_val_steps=0, callbacks=callbacks, **kw)


def bench_synthetic(cfg, n_cameras: int, args) -> dict:
    """Training and validation step times of one variant on synthetic batches."""
    import lightning as L
    import torch
    from torch.utils.data import DataLoader

    from bevbench.models import count_parameters
    from bevbench.training.callbacks import StepTimer

    L.seed_everything(0, verbose=False)
    bs = int(cfg.loader.batch_size)
    batch = synthetic_batch(cfg, n_cameras, bs)
    module = _synthetic_module(cfg, n_cameras)
    timer = StepTimer()
    n_train = args.steps + args.warmup
    t0 = time.perf_counter()
    fit = _trainer(cfg, args, [timer], max_steps=n_train, max_epochs=-1, limit_val_batches=0)
    fit.fit(module, train_dataloaders=DataLoader(_Repeat(batch, n_train), batch_size=None))
    if args.val_steps > 0:
        val = _trainer(cfg, args, [timer], limit_val_batches=args.val_steps)
        val.validate(module, dataloaders=DataLoader(_Repeat(batch, args.val_steps), batch_size=None), verbose=False)
    wall = time.perf_counter() - t0
    times = timer.times[args.warmup:]
    val_times = timer.val_times[1:] or timer.val_times  # the first validation batch pays for the mode switch
    s_step = statistics.median(times)
    out = {
        "s_per_step": round(s_step, 4),
        "samples_per_s": round(bs / s_step, 3),
        "s_per_step_mean": round(statistics.fmean(times), 4),
        "s_per_val_step": round(statistics.median(val_times), 4) if val_times else None,
        "steps_timed": len(times),
        "batch_size": bs,
        "parameters": count_parameters(module.net),
        "channels_last": bool(cfg.train.channels_last),
        "wall_s": round(wall, 2),
        "torch_threads": torch.get_num_threads(),
    }
    if torch.cuda.is_available() and fit.strategy.root_device.type == "cuda":
        out["cuda_max_memory_gib"] = round(torch.cuda.max_memory_allocated() / 2**30, 2)
    return out


def bench_dataset(cfg, data_dir: Path, args) -> dict:
    """The project's BevModule and loader on a dataset folder (needs the full install: cv2, pandas, ...)."""
    import lightning as L
    import torch

    from bevbench.data.datamodule import BevDataModule
    from bevbench.models import count_parameters
    from bevbench.training.callbacks import StepTimer
    from bevbench.training.module import BevModule

    class Ends(L.Callback):
        def __init__(self):
            self.ends = []

        def on_train_batch_end(self, *a):
            self.ends.append(time.perf_counter())

    L.seed_everything(0, verbose=False)
    module = BevModule(cfg.to_dict())
    timer, ends = StepTimer(), Ends()
    trainer = _trainer(cfg, args, [timer, ends], max_steps=args.steps + args.warmup, max_epochs=-1, limit_val_batches=0)
    dm = BevDataModule(cfg, data_dir)
    t0 = time.perf_counter()
    trainer.fit(module, train_dataloaders=dm.train_dataloader())
    wall = time.perf_counter() - t0
    times = timer.times[args.warmup:]
    gaps = [b - a for a, b in zip(ends.ends[args.warmup:], ends.ends[args.warmup + 1:])]
    s_step = statistics.median(times)
    bs = int(cfg.loader.batch_size)
    return {
        "s_per_step": round(s_step, 4), "samples_per_s": round(bs / s_step, 3),
        "s_per_step_with_loading": round(statistics.median(gaps), 4) if gaps else None,
        "s_per_step_mean": round(statistics.fmean(times), 4), "s_per_val_step": None, "steps_timed": len(times),
        "batch_size": bs, "parameters": count_parameters(module.net), "channels_last": bool(cfg.train.channels_last),
        "wall_s": round(wall, 2), "torch_threads": torch.get_num_threads(),
    }


def projection(cfg, res: dict) -> dict:
    """The preset's full run from the measured step times: epochs x steps per epoch (+ a validation pass per epoch)."""
    bs, epochs = int(cfg.loader.batch_size), int(cfg.train.epochs)
    steps = math.ceil(int(cfg.generate.frames_train) / bs)
    val_steps = math.ceil(int(cfg.generate.frames_val) / bs)
    train_s = res["s_per_step"] * steps * epochs
    val_s = (res["s_per_val_step"] if res.get("s_per_val_step") else res["s_per_step"] / 3.0) * val_steps * epochs
    return {"epochs": epochs, "steps_per_epoch": steps, "projected_s": round(train_s + val_s, 1),
            "train_hours": round(train_s / 3600, 3), "validation_hours": round(val_s / 3600, 3),
            "projected_hours": round((train_s + val_s) / 3600, 3)}


def _duration(hours: float) -> str:
    return f"{hours:.2f} h" if hours >= 1 else f"{hours * 60:.1f} min"


def _variants(names: list[str]) -> list[str]:
    out = []
    for name in names:
        key = name if name in VARIANTS else f"{name}-4cam"  # a bare model name: its 4-camera variant
        if key not in VARIANTS:
            raise SystemExit(f"benchmarks/train.py: --models: unknown {name!r}; valid: {', '.join(VARIANTS)}")
        out.append(key)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--accelerator", default="cpu", help="Lightning accelerator: cpu | gpu | auto (default cpu)")
    ap.add_argument("--precision", default=None, help="Lightning precision (default: the preset's train.precision)")
    ap.add_argument("--steps", type=int, default=20, help="timed training steps per model")
    ap.add_argument("--warmup", type=int, default=3, help="untimed first steps (cudnn autotuning, allocator)")
    ap.add_argument("--val-steps", type=int, default=5, help="validation batches timed per model (0: none)")
    ap.add_argument("--data", type=Path, default=None, help="dataset folder of the preset (default: synthetic batches)")
    ap.add_argument("--models", nargs="+", default=list(VARIANTS), help=f"variants: {', '.join(VARIANTS)}")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    args = ap.parse_args(argv)

    import torch

    from bevbench.config import parse_set_args, resolve

    results = {}
    for key in _variants(args.models):
        name, n_cam = VARIANTS[key]
        overrides = {**parse_set_args(args.set), "model.name": name, "loader.cameras": n_cam,
                     "loader.workers": min(2, os.cpu_count() or 1)}
        cfg = resolve(args.preset, overrides)
        r = bench_dataset(cfg, args.data, args) if args.data else bench_synthetic(cfg, n_cam, args)
        r.update(projection(cfg, r), precision=args.precision or cfg.train.precision)
        results[key] = r
        val = f", {r['s_per_val_step']:.4f} s/val step" if r.get("s_per_val_step") else ""
        print(f"{key}: {r['s_per_step']:.4f} s/step{val} (batch {r['batch_size']}, {r['precision']}), "
              f"{r['samples_per_s']:.1f} samples/s -> projected {args.preset} run: {r['epochs']} epochs x "
              f"{r['steps_per_epoch']} steps = {_duration(r['projected_hours'])} "
              f"({_duration(r['train_hours'])} training + {_duration(r['validation_hours'])} validation)", flush=True)
    device = torch.cuda.get_device_name(0) if args.accelerator in ("gpu", "cuda") and torch.cuda.is_available() else platform.processor()
    out = {
        "preset": args.preset,
        "data": str(args.data) if args.data else "synthetic",
        "accelerator": args.accelerator,
        **results,
        "machine": {"cpus": os.cpu_count(), "device": device or platform.machine(), "torch": torch.__version__,
                    "loadavg_at_end": [round(x, 2) for x in os.getloadavg()], "python": platform.python_version()},
        "note": "median over timed steps; on a shared CPU the figures are pessimistic when loadavg > cpus",
    }
    if args.out:
        from bevbench.io import atomic_write_json

        atomic_write_json(args.out, out)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
