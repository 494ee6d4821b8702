"""Training callbacks: per-epoch prediction figure, checkpoint artifacts, step timing.

All of them talk to MLflow through the trainer's :class:`~bevbench.training.tracking.BevMLFlowLogger`
(``trainer.logger.experiment`` is an ``MlflowClient``, ``trainer.logger.run_id`` the run) and do nothing when
the trainer has no MLflow logger.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.loggers import MLFlowLogger

#: Display colours (RGB in [0,1]) of the BEV channels, drawn in this order over a dark background (the dynamic
#: vehicle and pedestrian channels last, on top).
CHANNEL_COLOURS = {"road": (0.55, 0.55, 0.58), "route": (0.90, 0.15, 0.15), "lane": (1.0, 0.85, 0.10),
                   "vehicle": (0.20, 0.55, 1.0), "pedestrian": (0.95, 0.30, 0.95)}
BACKGROUND = (0.08, 0.08, 0.10)


def _mlflow(trainer: "L.Trainer") -> MLFlowLogger | None:
    for logger in trainer.loggers:
        if isinstance(logger, MLFlowLogger):
            return logger
    return None


def _channels(n: int, channels=None) -> list[str]:
    """The channel names of a [C,...] BEV tensor: ``channels``, else the study's three."""
    from bevbench.data.format import CHANNELS  # lazily: StepTimer & co. import without the data stack (cv2, pandas)

    names = list(channels) if channels is not None else list(CHANNELS)
    if len(names) != n:
        raise ValueError(f"{n} BEV channels but names {names}")
    return names


def bev_to_rgb(bev: np.ndarray | torch.Tensor, channels=None) -> np.ndarray:
    """BEV channels ``[C,h,w]`` ({0,1} or probabilities, > 0.5 drawn; ``channels`` names them, default road, lane,
    route) -> RGB float ``[h,w,3]``, in the order of :data:`CHANNEL_COLOURS`."""
    bev = bev.detach().float().cpu().numpy() if isinstance(bev, torch.Tensor) else np.asarray(bev, dtype=np.float32)
    names = _channels(bev.shape[0], channels)
    rgb = np.empty(bev.shape[1:] + (3,), np.float32)  # [h,w,3]
    rgb[:] = BACKGROUND
    for name in CHANNEL_COLOURS:
        if name in names:
            rgb[bev[names.index(name)] > 0.5] = CHANNEL_COLOURS[name]
    return rgb


def prediction_figure(batch: dict[str, Any], probs: torch.Tensor, camera_index: int, title: str = "", channels=None,
                      normalisation=None):
    """Matplotlib figure, one row per frame: camera image, input trajectory, ground truth, prediction.

    ``batch`` holds ``images [B,N,3,H,W]`` normalised with ``normalisation`` (mean, std; default ImageNet), ``trajectory [B,1,h,w]``, ``bev [B,C,h,w]``;
    ``probs [B,C,h,w]`` are the predicted probabilities of ``channels`` (default road, lane, route). Each
    prediction panel's title gives its per-frame IoU.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    from bevbench.data.dataset import IMAGENET, denormalize_images
    from bevbench.training.metrics import per_frame_iou

    n = probs.shape[0]
    names = _channels(probs.shape[1], channels)
    ious = per_frame_iou(probs, batch["bev"]).numpy()  # [B,C]
    cams = denormalize_images(batch["images"][:, camera_index].float().cpu(), normalisation or IMAGENET).clamp(0, 255) / 255.0  # [B,3,H,W]
    fig, axes = plt.subplots(n, 4, figsize=(13, 3.2 * n), squeeze=False, gridspec_kw={"width_ratios": [1.8, 1, 1, 1]})
    for i in range(n):
        meta = f"{batch['town'][i]} r{int(batch['route'][i]):02d} f{int(batch['frame'][i])} ({batch['segment'][i]})"
        panels = [
            (cams[i].permute(1, 2, 0).numpy(), f"camera {camera_index}: {meta}"),
            (batch["trajectory"][i, 0].float().cpu().numpy(), "input trajectory"),
            (bev_to_rgb(batch["bev"][i], names), "ground truth"),
            (bev_to_rgb(probs[i], names), "prediction  IoU " + " ".join(f"{c[0]}={v:.2f}" for c, v in zip(names, ious[i]))),
        ]
        for ax, (img, label) in zip(axes[i], panels):
            ax.imshow(img, cmap="gray" if img.ndim == 2 else None, interpolation="nearest")
            ax.set_title(label, fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])
    handles = [Patch(color=CHANNEL_COLOURS[c], label=c) for c in names]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), frameon=False)
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.03, 1, 0.97 if title else 1))
    return fig


class PredictionFigures(L.Callback):
    """After each validation epoch, log a PNG of predictions vs ground truth on fixed validation frames.

    The frames are ``n_frames`` evenly spaced indices of the validation dataset (the same every epoch); the
    figure goes to the run as ``predictions/epoch_<NNN>.png``.
    """

    def __init__(self, n_frames: int = 4, camera_index: int = 0):
        super().__init__()
        self.n_frames = int(n_frames)
        self.camera_index = int(camera_index)
        self._batch: dict[str, Any] | None = None
        self._norm = None  # (mean, std) of the validation loader's images

    def _fixed_batch(self, trainer: "L.Trainer") -> dict[str, Any] | None:
        if self._batch is None:
            loader = trainer.val_dataloaders
            if isinstance(loader, (list, tuple)):
                loader = loader[0] if loader else None
            if loader is None or len(loader.dataset) == 0:
                return None
            ds = loader.dataset
            idx = np.unique(np.linspace(0, len(ds) - 1, min(self.n_frames, len(ds))).round().astype(int))
            from bevbench.data.dataset import finalize_batch

            self._norm = norm = getattr(loader, "normalisation", None)
            raw = loader.collate_fn([ds[int(i)] for i in idx])
            self._batch = finalize_batch(raw, norm) if norm else finalize_batch(raw)  # uint8 -> normalised float
        return self._batch

    def on_validation_epoch_end(self, trainer: "L.Trainer", pl_module: "L.LightningModule") -> None:
        logger = _mlflow(trainer)
        if logger is None or trainer.sanity_checking or self.n_frames <= 0 or not trainer.is_global_zero:
            return
        batch = self._fixed_batch(trainer)
        if batch is None:
            return
        import matplotlib.pyplot as plt

        dev = {k: v.to(pl_module.device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        with torch.no_grad():
            probs = torch.sigmoid(pl_module(dev).float()).cpu()  # [B,C,h,w]
        epoch = trainer.current_epoch
        fig = prediction_figure(batch, probs, self.camera_index, title=f"epoch {epoch}  step {trainer.global_step}",
                                channels=getattr(pl_module, "channels", None),
                                normalisation=self._norm)
        try:
            logger.experiment.log_figure(logger.run_id, fig, f"predictions/epoch_{epoch:03d}.png")
        finally:
            plt.close(fig)


class CheckpointArtifacts(L.Callback):
    """At the end of training, log the run folder's ``best.ckpt`` and ``last.ckpt`` as ``checkpoints/`` artifacts."""

    def __init__(self, run_dir: str | Path, names: tuple[str, ...] = ("best.ckpt", "last.ckpt")):
        super().__init__()
        self.run_dir = Path(run_dir)
        self.names = names

    def on_train_end(self, trainer: "L.Trainer", pl_module: "L.LightningModule") -> None:
        logger = _mlflow(trainer)
        if logger is None or not trainer.is_global_zero:
            return
        for name in self.names:
            path = self.run_dir / name
            if path.is_file():
                logger.experiment.log_artifact(logger.run_id, str(path), "checkpoints")


class StepTimer(L.Callback):
    """Wall-clock seconds of each training step (batch start to batch end, loading excluded) in ``times``.

    On a CUDA device the timer synchronises the device at both ends, so a step's time includes its kernels
    (otherwise it would measure only how fast the host queues them). Validation batches go to ``val_times``.
    """

    def __init__(self) -> None:
        super().__init__()
        self.times: list[float] = []
        self.val_times: list[float] = []
        self._t0 = 0.0

    @staticmethod
    def _now(pl_module) -> float:
        if pl_module.device.type == "cuda":
            torch.cuda.synchronize(pl_module.device)
        return time.perf_counter()

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self._t0 = self._now(pl_module)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.times.append(self._now(pl_module) - self._t0)

    def on_validation_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0) -> None:
        self._t0 = self._now(pl_module)

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        if not trainer.sanity_checking:
            self.val_times.append(self._now(pl_module) - self._t0)


def _one_cycle(trainer: "L.Trainer"):
    for config in trainer.lr_scheduler_configs:
        if isinstance(config.scheduler, torch.optim.lr_scheduler.OneCycleLR):
            return config.scheduler
    return None


class OneCycleControl(L.Callback):
    """End training (with a final validation) when the OneCycle schedule ends; optionally fit it to a time budget.

    * Always: when ``global_step`` reaches the schedule's ``total_steps`` the trainer is asked to stop, so that
      Lightning runs the validation (and the checkpoints) of that last step even in the middle of an epoch.
    * ``max_seconds`` (``train.max_time_min``): after ``warmup_steps`` steps the wall-clock time per step
      (loading included) is measured and the schedule is shortened to the steps that fit in the remaining
      time, minus the validation passes expected in it, so the learning rate anneals fully before the
      Trainer's ``max_time`` would cut it. A run limited by wall-clock time depends on the machine's speed
      anyway; with ``max_seconds=None`` the schedule is exactly ``Trainer.estimated_stepping_batches``.
    """

    def __init__(self, max_seconds: float | None = None, warmup_steps: int = 4, val_batches: int = 0, safety: float = 0.92):
        super().__init__()
        self.max_seconds = max_seconds
        self.warmup_steps = int(warmup_steps)
        self.val_batches = int(val_batches)
        self.safety = float(safety)
        self._t_start: float | None = None
        self._ends: list[float] = []
        self.fitted_total: int | None = None

    def on_train_start(self, trainer, pl_module) -> None:
        self._t_start = time.monotonic()
        self._ends = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self._ends.append(time.monotonic())
        sched = _one_cycle(trainer)
        if sched is None:
            return
        if self.max_seconds and self.fitted_total is None and len(self._ends) == self.warmup_steps + 1:
            self._fit(trainer, pl_module, sched)
        if trainer.global_step >= sched.total_steps:
            trainer.should_stop = True

    def _fit(self, trainer, pl_module, sched) -> None:
        step_s = float(np.median(np.diff(self._ends[1:]))) if len(self._ends) > 2 else self._ends[-1] - self._ends[0]
        elapsed = self._elapsed(trainer)
        remaining = self.max_seconds * self.safety - elapsed
        val_s = self.val_batches * step_s / 3.0  # forward only, roughly a third of a training step
        per_epoch = max(1, int(trainer.num_training_batches)) if trainer.num_training_batches != float("inf") else None
        steps = int(remaining / step_s)
        for _ in range(3):  # a validation pass per epoch boundary inside the budget, plus the final one
            n_val = 1 + (steps // per_epoch if per_epoch else 0)
            steps = int(max(0.0, remaining - n_val * val_s) / step_s)
        total = max(trainer.global_step + 1, trainer.global_step + steps)
        total = int(trainer.strategy.broadcast(total, src=0))  # every process must end the schedule together
        self.fitted_total = total = min(total, int(sched.total_steps))
        if trainer.logger is not None:
            trainer.logger.log_metrics({"schedule/total_steps": float(total), "schedule/step_seconds": step_s}, step=trainer.global_step)
        if total >= sched.total_steps:
            return
        t = pl_module.cfg.train
        dummy = torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=t.lr)
        fresh = torch.optim.lr_scheduler.OneCycleLR(
            dummy, max_lr=t.lr, total_steps=total, pct_start=t.pct_start, div_factor=t.div_factor,
            final_div_factor=t.final_div_factor, cycle_momentum=False,
        )
        sched.total_steps = total
        sched._schedule_phases = fresh._schedule_phases  # torch's OneCycleLR keeps its phase ends here

    def _elapsed(self, trainer) -> float:
        from lightning.pytorch.callbacks import Timer

        for cb in trainer.callbacks:
            if isinstance(cb, Timer):
                return float(cb.time_elapsed("train"))
        return time.monotonic() - (self._t_start or time.monotonic())
