"""The one ``LightningModule`` of bevbench: wraps any BEV network (CVT, UNet, or a test's tiny module).

The network maps the batch dict (DESIGN.md) to logits ``[B,C,h,w]`` (``bev.channels``: road, lane, route,
optionally vehicle, pedestrian). The module adds the loss (``train.loss``: focal | l1, per-channel weights),
dataset-level IoU per channel and split (``{split}/iou_road`` ... ``{split}/iou_vehicle``), per-frame IoU and the IoU-vs-threshold curve (``train.threshold_grid``) on
test/evaluation, and the official CVT optimisation: AdamW with a
OneCycle schedule stepped every iteration (gradient clipping is the Trainer's ``gradient_clip_val``).

The only hyper-parameter saved in checkpoints is ``config`` (the plain nested dict of :class:`Config`), so a
checkpoint loads with ``torch.load(..., weights_only=True)`` (:func:`load_checkpoint`).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch import nn

from bevbench.config import CAMERA_LAYOUTS, Config
from bevbench.errors import BevbenchError
from bevbench.training.losses import build_loss
from bevbench.training.metrics import BevIoU, FrameIoUTable, ThresholdGridIoU, per_frame_iou

SPLITS = ("train", "val", "test")


def n_cameras(cfg: Config) -> int:
    """Number of cameras the loader gives: ``len(loader.camera_names)`` if set, else ``loader.cameras``."""
    if cfg.loader.camera_names:
        return len(cfg.loader.camera_names)
    if cfg.loader.cameras not in CAMERA_LAYOUTS:
        raise BevbenchError(f"no camera layout {cfg.loader.cameras!r}; valid: {', '.join(map(str, CAMERA_LAYOUTS))}", field="loader.cameras")
    return int(cfg.loader.cameras)


def build_network(cfg: Config) -> nn.Module:
    """The network of ``cfg.model`` for ``cfg``'s cameras, image size and BEV grid (``bevbench.models``)."""
    from bevbench.models import build_model

    return build_model(cfg.model, cfg.bev, n_cameras(cfg), (int(cfg.loader.image_height), int(cfg.loader.image_width)))


class BevModule(L.LightningModule):
    """Training / evaluation of a BEV network.

    Args:
        config: ``Config.to_dict()`` of the run (the only saved hyper-parameter).
        net: the network; ``None`` builds it from ``config`` with :func:`build_network`.
    """

    def __init__(self, config: dict[str, Any], net: nn.Module | None = None):
        super().__init__()
        self.save_hyperparameters({"config": config})
        self.cfg = Config.from_dict(config)
        self.net = net if net is not None else build_network(self.cfg)
        if self.cfg.train.channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)
        #: the BEV channels predicted, in order (``bev.channels``)
        self.channels = tuple(self.cfg.bev.channels)
        self.loss_fn = build_loss(self.cfg.train, self.channels)
        self.threshold = float(self.cfg.train.threshold)
        self.iou = nn.ModuleDict({f"{s}_iou": BevIoU(self.threshold, self.channels) for s in SPLITS})  # "train" is a Module attribute
        #: Metric prefix of test-stage logs (``evaluate(split_name=...)`` sets it; default "test").
        self.eval_split = "test"
        #: Per-frame IoU rows of the last test run (FRAME_COLUMNS).
        self.frame_table = FrameIoUTable(self.channels)
        try:
            self.grid_iou = ThresholdGridIoU(self.cfg.train.threshold_grid, len(self.channels))
        except ValueError as exc:
            raise BevbenchError(str(exc), field="train.threshold_grid") from exc
        #: Dataset-level IoU ``[T, C]`` at each ``train.threshold_grid`` value of the last test run (CPU float64).
        self.threshold_curve = None

    # ------------------------------------------------------------------------------------------- forward
    def forward(self, batch: dict[str, Any]) -> torch.Tensor:
        """Batch dict -> logits ``[B,C,h,w]``."""
        return self.net(batch)

    def _step(self, batch: dict[str, Any], split: str, prefix: str) -> tuple[torch.Tensor, torch.Tensor]:
        target = batch["bev"]  # [B,C,h,w] float {0,1}
        logits = self(batch)  # [B,C,h,w]
        if logits.shape[1] != target.shape[1]:
            raise BevbenchError(f"the network predicts {logits.shape[1]} channels, the batch has {target.shape[1]} targets "
                                f"({', '.join(self.channels)})", field="bev.channels")
        loss, per_channel = self.loss_fn(logits, target)  # [], [C]
        probs = torch.sigmoid(logits.detach().float())  # [B,C,h,w]
        self.iou[f"{split}_iou"].update(probs, target)
        bs = target.shape[0]
        self.log(f"{prefix}/loss", loss, on_step=False, on_epoch=True, batch_size=bs, prog_bar=split != "train")
        for i, name in enumerate(self.channels):
            self.log(f"{prefix}/loss_{name}", per_channel[i], on_step=False, on_epoch=True, batch_size=bs)
        return loss, probs

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        loss, _ = self._step(batch, "train", "train")
        self.log("train/loss_step", loss, on_step=True, on_epoch=False, prog_bar=True, batch_size=batch["bev"].shape[0])
        return loss

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        self._step(batch, "val", "val")

    def test_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        _, probs = self._step(batch, "test", self.eval_split)
        self.frame_table.add(batch, per_frame_iou(probs, batch["bev"], self.threshold))
        self.grid_iou.update(probs, batch["bev"])

    def predict_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        """Probabilities ``[B,C,h,w]``."""
        return torch.sigmoid(self(batch))

    # ------------------------------------------------------------------------------------------- epoch ends
    def _log_iou(self, split: str, prefix: str) -> None:
        values = self.iou[f"{split}_iou"].compute()
        self.log_dict({f"{prefix}/{k}": v for k, v in values.items()}, prog_bar=split != "train")
        self.iou[f"{split}_iou"].reset()

    def on_train_epoch_end(self) -> None:
        self._log_iou("train", "train")

    def on_validation_epoch_end(self) -> None:
        if not self.trainer.sanity_checking:
            self._log_iou("val", "val")
        else:
            self.iou["val_iou"].reset()

    def on_test_epoch_start(self) -> None:
        self.frame_table = FrameIoUTable(self.channels)
        self.iou["test_iou"].reset()
        self.grid_iou.reset()
        self.threshold_curve = None

    def on_test_epoch_end(self) -> None:
        self._log_iou("test", self.eval_split)
        self.threshold_curve = self.grid_iou.compute().cpu()  # [T,C]
        self.grid_iou.reset()

    # ------------------------------------------------------------------------------------------- optimisation
    def configure_optimizers(self):
        """AdamW(lr, weight_decay) + OneCycleLR over all training steps, stepped per iteration (official CVT)."""
        t = self.cfg.train
        for key in ("lr", "pct_start", "div_factor", "final_div_factor"):
            if not float(getattr(t, key)) > 0:
                raise BevbenchError(f"must be > 0, got {getattr(t, key)!r}", field=f"train.{key}")
        if not t.pct_start < 1:
            raise BevbenchError(f"must be < 1, got {t.pct_start!r}", field="train.pct_start")
        optimizer = torch.optim.AdamW(self.parameters(), lr=t.lr, weight_decay=t.weight_decay)
        total = self.trainer.estimated_stepping_batches
        if not (0 < total < float("inf")):
            raise BevbenchError(f"cannot size the OneCycle schedule: {total} training steps", field="train.epochs/max_steps")
        scheduler = torch.optim.lr_scheduler.OneCycleLR(
            optimizer,
            max_lr=t.lr,
            total_steps=int(total),
            pct_start=t.pct_start,
            div_factor=t.div_factor,
            final_div_factor=t.final_div_factor,
            cycle_momentum=False,
        )
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step", "frequency": 1}}


def load_checkpoint(path: str | Path, net: nn.Module | None = None, map_location: str | torch.device = "cpu") -> BevModule:
    """A :class:`BevModule` from a checkpoint read with ``torch.load(weights_only=True)`` (eval mode).

    ``net`` is the (untrained) network to load the weights into; ``None`` rebuilds it from the saved config.
    """
    path = Path(path)
    if not path.is_file():
        raise BevbenchError("missing checkpoint", path=path)
    ckpt = torch.load(path, map_location=map_location, weights_only=True)
    try:
        config = ckpt["hyper_parameters"]["config"]
        state = ckpt["state_dict"]
    except (KeyError, TypeError) as exc:
        raise BevbenchError("not a bevbench checkpoint (no hyper_parameters.config / state_dict)", path=path) from exc
    module = BevModule(config, net=net)
    module.load_state_dict(state)
    return module.eval()
