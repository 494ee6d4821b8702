"""Model cost and speed: parameters, GFLOPs, batch-1 inference frames/s and training samples/s on this machine.

    python benchmarks/models.py --preset paper --out reports/benchmarks/models.json [--threads N]
        [--iters 10] [--rounds 5] [--train-batch B] [--train-steps 3] [--only cvt-4cam]

Every registered model (``bevbench.models.registry``) at the camera counts of the sweep grids, on the preset's
camera images (paper: 256 x 144): ``cvt-3cam``, ``cvt-4cam``, ``unet-4cam``, ``lift-3cam``, ``lift-4cam`` in the
``study`` variant, ``cvt-3cam-fast``, ``cvt-4cam-fast`` in the ``fast`` one (it changes only the CVT's section),
and ``cvt-4cam-study+resize``, ``+taps``, ``+decoder`` each add one of the fast variant's choices to the study
CVT (what each costs and saves). Backbone weights are random (``model.pretrained`` does not change the speed,
and the paper's ImageNet B4 needs a model hub). Every entry has ``variant``, ``overrides``, ``params``, ``gflops`` (forward, batch 1,
torch.utils.flop_counter.FlopCounterMode, 1 multiply-add = 2 FLOPs; CPU flash-attention counted with torch's
SDPA formula), ``infer_fps_b1`` (eval + ``inference_mode`` + channels_last, 5 warm-up passes, then
``--rounds`` rounds of ``--iters`` passes at batch 1; the best round's frames/s, because the box is shared;
``infer_fps_b1_overall`` and ``infer_fps_b1_rounds`` give all rounds), ``infer_ms_b1_median``,
``infer_cpu_ms_b1``, ``train_samples_per_s`` and ``train_cpu_s_per_step`` (AdamW + focal loss fwd+bwd+step at
``train_batch``, 1 warm-up step then ``--train-steps`` timed; process CPU seconds beside the wall clock) and the
sizes used. Top level ``meta``: torch version and thread count, CPU
count, 1-minute load average before/after (the box is shared: a high load means the figures are
pessimistic), preset, image and BEV sizes. Inputs are synthetic (random images, the preset's rig
calibration); no dataset is needed.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from synthetic_batch import synthetic_batch  # noqa: E402  (shared with the other benchmark)

#: The fast variant's choices, each measured alone on top of the study model they change (keys of
#: MODEL_VARIANTS["fast"], all in one model's section ``model.<name>.*``).
CHOICES = {
    "resize": ("model.cvt.image_height", "model.cvt.image_width"),
    "taps": ("model.cvt.taps",),
    "decoder": ("model.cvt.decoder_channels",),
}


def entries() -> dict[str, tuple[str, int, dict]]:
    """Benchmark entry -> (model name, cameras, dotted overrides incl. ``model.variant``): every registered model
    (``bevbench.models.registry``) at each camera count the sweep grids give it (4 for a model in no grid), each
    named variant that changes its own section (``-fast``), and the fast variant's choices one at a time."""
    from bevbench.config import EXTENDED_GRID, MODEL_VARIANTS
    from bevbench.models import registry

    fast = MODEL_VARIANTS["fast"]
    assert sorted(k for keys in CHOICES.values() for k in keys) == sorted(fast), "CHOICES must cover the fast variant"
    layouts: dict[str, set[int]] = {}
    for e in EXTENDED_GRID:
        layouts.setdefault(e["model"], set()).add(int(e["cameras"]))
    out = {}
    for name in registry.names():
        for n in sorted(layouts.get(name, {4})):
            out[f"{name}-{n}cam"] = (name, n, {"model.variant": "study"})
            for variant, deltas in MODEL_VARIANTS.items():
                if variant != "study" and any(k.startswith(f"model.{name}.") for k in deltas):
                    out[f"{name}-{n}cam-{variant}"] = (name, n, {"model.variant": variant})
    for choice, keys in CHOICES.items():
        name = keys[0].split(".")[1]
        out[f"{name}-4cam-study+{choice}"] = (name, 4, {"model.variant": "study", **{k: fast[k] for k in keys}})
    return out


VARIANTS = entries()


def count_gflops(model, batch) -> float:
    """Forward GFLOPs (2 per multiply-add) of one pass on ``batch``."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

    def cpu_sdpa(q, k, v, *args, out_shape=None, **kwargs) -> int:
        return sdpa_flop_count(q, k, v)

    mapping = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: cpu_sdpa}
    counter = FlopCounterMode(display=False, custom_mapping=mapping)
    with torch.no_grad(), counter:
        model(batch)
    return counter.get_total_flops() / 1e9


def _sync(batch) -> None:
    """Wait for the device's queued kernels (CUDA runs asynchronously; a timer must not stop before them)."""
    import torch

    if batch["images"].is_cuda:
        torch.cuda.synchronize(batch["images"].device)


def _to(batch: dict, device: str) -> dict:
    return {k: v.to(device) for k, v in batch.items()}


class _PlainProgress:
    """Stand-in for rich's Progress where rich is not installed (a bare GPU box: torch, lightning, timm only)."""

    def __init__(self):
        self.console = self

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def add_task(self, *a, **k):
        return 0

    def update(self, *a, **k):
        pass

    def advance(self, *a, **k):
        pass

    def print(self, *a, **k):
        print(*a, flush=True)


def time_inference(model, batch, iters: int, rounds: int, warmup: int = 5) -> dict:
    """Batch-size-of-``batch`` inference timing (eval + inference_mode): ``rounds`` rounds of ``iters`` passes.

    The box is shared, so one burst of other work can ruin a round: ``infer_fps_b1`` is the best round's
    frames/s (as ``timeit`` takes the minimum), ``infer_fps_b1_overall`` all rounds together, plus the median
    pass latency and the process CPU milliseconds per frame (all threads).
    """
    import torch

    times, round_fps = [], []
    with torch.inference_mode():
        for _ in range(warmup):
            model(batch)
        _sync(batch)
        cpu0, wall0 = time.process_time(), time.perf_counter()
        for _ in range(rounds):
            r0 = time.perf_counter()
            for _ in range(iters):
                t = time.perf_counter()
                model(batch)
                _sync(batch)
                times.append(time.perf_counter() - t)
            round_fps.append(batch["images"].shape[0] * iters / (time.perf_counter() - r0))
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    n = batch["images"].shape[0] * iters * rounds
    return {
        "infer_fps_b1": round(max(round_fps), 2),
        "infer_fps_b1_overall": round(n / wall, 2),
        "infer_fps_b1_rounds": [round(f, 2) for f in round_fps],
        "infer_ms_b1_median": round(1000 * statistics.median(times), 1),
        "infer_cpu_ms_b1": round(1000 * cpu / n, 1),
    }


def time_training(model, batch, steps: int) -> tuple[float, float]:
    """(samples/s, process CPU seconds per step) of AdamW steps (focal loss, fwd + bwd + step) after a warm-up step."""
    import torch
    from torchvision.ops import sigmoid_focal_loss

    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def step():
        opt.zero_grad(set_to_none=True)
        loss = sigmoid_focal_loss(model(batch), batch["bev"], reduction="mean")
        loss.backward()
        opt.step()

    step()
    _sync(batch)
    t, cpu = time.perf_counter(), time.process_time()
    for _ in range(steps):
        step()
    _sync(batch)
    wall, cpu = time.perf_counter() - t, time.process_time() - cpu
    return batch["images"].shape[0] * steps / wall, cpu / steps


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--set", action="append", default=[], help="config override key=value (repeatable)")
    ap.add_argument("--out", default=None, help="JSON path (default reports/benchmarks/models.json, models-cuda.json on --device cuda)")
    ap.add_argument("--device", default="cpu", help="torch device: cpu | cuda | cuda:N (default cpu)")
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    ap.add_argument("--iters", type=int, default=10, help="timed batch-1 inference passes per round")
    ap.add_argument("--rounds", type=int, default=5, help="inference rounds (best round -> infer_fps_b1)")
    ap.add_argument("--train-batch", type=int, default=0, help="training batch (0: the preset's loader.batch_size)")
    ap.add_argument("--train-steps", type=int, default=3)
    ap.add_argument("--only", action="append", choices=sorted(VARIANTS), help="run only these variants")
    args = ap.parse_args(argv)

    import torch

    try:
        from rich.progress import Progress
    except ImportError:  # the GPU path needs only torch, torchvision, lightning, timm, torchmetrics
        Progress = _PlainProgress

    from bevbench.config import apply_overrides, parse_set_args, resolve
    from bevbench.io import atomic_write_json
    from bevbench.models import build_model, count_parameters

    device = args.device
    args.out = args.out or ("reports/benchmarks/models.json" if device == "cpu" else f"reports/benchmarks/models-{device.split(':')[0]}.json")

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = resolve(args.preset, parse_set_args(args.set))
    train_batch = args.train_batch or cfg.loader.batch_size
    image_hw = (cfg.loader.image_height, cfg.loader.image_width)
    out: dict = {
        "meta": {
            "preset": args.preset,
            "overrides": args.set,
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "cpu_count": os.cpu_count(),
            "machine": platform.processor() or platform.machine(),
            "load_avg_1min_before": os.getloadavg()[0],
            "image_size": list(image_hw),
            "bev_size": [cfg.bev.height, cfg.bev.width],
            "train_batch": train_batch,
        }
    }
    variants = args.only or list(VARIANTS)
    with Progress() as progress:
        task = progress.add_task("models", total=len(variants) * 3)
        for key in variants:
            name, n_cam, overrides = VARIANTS[key]
            mcfg = apply_overrides(cfg, {**overrides, "model.name": name}).model
            torch.manual_seed(0)
            model = build_model(mcfg, cfg.bev, n_cam, image_hw, init_weights=False).to(device).eval()
            b1 = _to(synthetic_batch(cfg, n_cam, 1), device)
            progress.update(task, description=f"{key}: flops")
            res = {"variant": mcfg.variant, "overrides": overrides, "params": count_parameters(model),
                   "gflops": round(count_gflops(model, b1), 3)}
            progress.advance(task)
            progress.update(task, description=f"{key}: inference")
            model = model.to(memory_format=torch.channels_last)
            res.update(time_inference(model, b1, args.iters, args.rounds))
            progress.advance(task)
            progress.update(task, description=f"{key}: training")
            res["train_samples_per_s"] = res["train_cpu_s_per_step"] = None  # --train-steps 0 skips training
            if args.train_steps > 0:
                sps, cpu = time_training(model, _to(synthetic_batch(cfg, n_cam, train_batch), device), args.train_steps)
                res.update(train_samples_per_s=round(sps, 3), train_cpu_s_per_step=round(cpu, 2))
                # the preset's full run at this rate: train.epochs x generate.frames_train samples (paper: 50 x 19,287)
                res.update(train_s_per_step=round(train_batch / sps, 4),
                           projected_train_hours=round(cfg.train.epochs * cfg.generate.frames_train / sps / 3600, 2))
                progress.console.print(f"{key}: {res['train_s_per_step']} s/step (batch {train_batch}) -> projected "
                                       f"{cfg.train.epochs}-epoch {args.preset} run: {res['projected_train_hours']} h")
            res.update(train_batch=train_batch, cameras=n_cam, model=name, device=device)
            progress.advance(task)
            out[key] = res
            progress.console.print(f"{key}: {res}")
            del model
    out["meta"]["load_avg_1min_after"] = os.getloadavg()[0]
    atomic_write_json(args.out, out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
