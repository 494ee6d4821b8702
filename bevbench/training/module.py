"""The one ``LightningModule`` of bevbench: wraps any BEV network (CVT, UNet, or a test's tiny module).

The network maps the batch dict (DESIGN.md) to logits ``[B,C,h,w]`` (``bev.channels``: road, lane, route,
optionally vehicle, pedestrian). The module adds the loss (``train.loss``: focal | l1, per-channel weights),
dataset-level IoU per channel and split (``{split}/iou_road`` ... ``{split}/iou_vehicle``), per-frame IoU and the IoU-vs-threshold curve (``train.threshold_grid``) on
test/evaluation, and the official CVT optimisation: AdamW with a
OneCycle schedule stepped every iteration (gradient clipping is the Trainer's ``gradient_clip_val``).

The blind pass (``blind_eval``, on in every evaluation): each test batch also goes through the network with every
camera image replaced by the mean image of the model's normalisation (all zeros after normalising) and the route
raster kept, into its own metrics: ``{split}/blind/iou_<channel>`` and ``{split}/vision_gain/iou_<channel>`` (IoU
minus blind IoU), the blind per-frame IoU (``blind_frame_table``) and the blind IoU-vs-threshold curve.
A model that scores the same blind has learned a prior from the route raster, not vision.

Levers against that prior (docs/training.md, "Vision levers"; all off by default, as in the study):
``train.route_dropout`` blanks the route raster of a training sample with that probability (a draw per sample
seeded by ``train.seed`` and the step, so a resumed run draws the same), ``train.backbone_lr_scale`` scales the
backbone's learning rate, ``model.backbone_bn = frozen`` keeps the backbone's BatchNorms in eval mode with frozen
affine parameters.

The only hyper-parameter saved in checkpoints is ``config`` (the plain nested dict of :class:`Config`), so a
checkpoint loads with ``torch.load(..., weights_only=True)`` (:func:`load_checkpoint`).
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch import nn

from bevbench.config import CAMERA_LAYOUTS, Config
from bevbench.errors import BevbenchError
from bevbench.models.backbone import Backbone
from bevbench.training.losses import build_loss
from bevbench.training.metrics import BevIoU, EpochMean, FrameIoUTable, ThresholdGridIoU, per_frame_iou

SPLITS = ("train", "val", "test")


def n_cameras(cfg: Config) -> int:
    """Number of cameras the loader gives: ``len(loader.camera_names)`` if set, else ``loader.cameras``."""
    if cfg.loader.camera_names:
        return len(cfg.loader.camera_names)
    if cfg.loader.cameras not in CAMERA_LAYOUTS:
        raise BevbenchError(f"no camera layout {cfg.loader.cameras!r}; valid: {', '.join(map(str, CAMERA_LAYOUTS))}", field="loader.cameras")
    return int(cfg.loader.cameras)


def build_network(cfg: Config) -> nn.Module:
    """The network of ``cfg.model`` (a registered model) for ``cfg``'s cameras, image size and BEV grid
    (:func:`bevbench.models.build_model`), its backbone initialised as ``model.pretrained`` says."""
    from bevbench.data.datamodule import camera_names
    from bevbench.models import build_model

    return build_model(cfg.model, cfg.bev, n_cameras(cfg), (int(cfg.loader.image_height), int(cfg.loader.image_width)),
                       camera_names(cfg.loader))


def backbones(net: nn.Module) -> list[Backbone]:
    """The shared-backbone modules of a network (one for the CVT, UNet and lift; none for a test's tiny model)."""
    return [m for m in net.modules() if isinstance(m, Backbone)]


def blind_batch(batch: dict[str, Any]) -> dict[str, Any]:
    """``batch`` with every camera image the normalisation's mean image (zeros after normalising), the route
    raster and the calibration kept: what the blind pass feeds the network."""
    return dict(batch, images=torch.zeros_like(batch["images"]))


class BevModule(L.LightningModule):
    """Training / evaluation of a BEV network.

    Args:
        config: ``Config.to_dict()`` of the run (the only saved hyper-parameter).
        net: the network; ``None`` builds it from ``config`` with :func:`build_network`.
    """

    def __init__(self, config: dict[str, Any], net: nn.Module | None = None, init_weights: bool = True):
        super().__init__()
        self.save_hyperparameters({"config": config})
        self.cfg = Config.from_dict(config)
        if net is None:
            build_cfg = self.cfg
            if not init_weights:  # random backbone weights: the checkpoint's come next
                build_cfg = copy.deepcopy(self.cfg)
                build_cfg.model.pretrained = "none"
            net = build_network(build_cfg)
        self.net = net
        t = self.cfg.train
        if not 0.0 <= float(t.route_dropout) < 1.0:
            raise BevbenchError(f"must be in [0, 1), got {t.route_dropout!r}", field="train.route_dropout")
        if not float(t.backbone_lr_scale) >= 0.0:
            raise BevbenchError(f"must be >= 0, got {t.backbone_lr_scale!r}", field="train.backbone_lr_scale")
        if self.cfg.train.channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)
        #: the BEV channels predicted, in order (``bev.channels``)
        self.channels = tuple(self.cfg.bev.channels)
        self.loss_fn = build_loss(self.cfg.train, self.channels)
        self.threshold = float(self.cfg.train.threshold)
        self.iou = nn.ModuleDict({f"{s}_iou": BevIoU(self.threshold, self.channels) for s in SPLITS})  # "train" is a Module attribute
        #: per split: the epoch's mean loss and per-channel losses, reduced over DDP ranks once at epoch end
        self.losses = nn.ModuleDict({f"{s}_loss": EpochMean(1 + len(self.channels)) for s in SPLITS})
        #: Metric prefix of test-stage logs (``evaluate(split_name=...)`` sets it; default "test").
        self.eval_split = "test"
        #: Per-frame IoU rows of the last test run (FRAME_COLUMNS), and of its blind pass (when it ran).
        self.frame_table = FrameIoUTable(self.channels)
        self.blind_frame_table = FrameIoUTable(self.channels)
        try:
            self.grid_iou = ThresholdGridIoU(self.cfg.train.threshold_grid, len(self.channels))
        except ValueError as exc:
            raise BevbenchError(str(exc), field="train.threshold_grid") from exc
        #: Dataset-level IoU ``[T, C]`` at each ``train.threshold_grid`` value of the last test run (CPU float64).
        self.threshold_curve = None
        #: Run the blind pass beside every test batch (``evaluate`` switches it on; module docstring).
        self.blind_eval = False
        self.blind_iou = BevIoU(self.threshold, self.channels)
        self.blind_grid_iou = ThresholdGridIoU(self.cfg.train.threshold_grid, len(self.channels))
        #: The blind pass's IoU curve ``[T, C]`` of the last test run (None without a blind pass).
        self.blind_threshold_curve = None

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
        self.losses[f"{split}_loss"].update(torch.cat([loss.detach().reshape(1), per_channel.detach().reshape(-1)]),
                                            weight=target.shape[0])
        return loss, probs

    def _route_dropout(self, batch: dict[str, Any]) -> dict[str, Any]:
        """``train.route_dropout``: the route raster of each sample blanked with that probability (seeded draw)."""
        p = float(self.cfg.train.route_dropout)
        if p <= 0.0:
            return batch
        traj = batch["trajectory"]  # [B,1,h,w]
        gen = torch.Generator().manual_seed(int(self.cfg.train.seed) * 1_000_003 + int(self.global_step))
        keep = (torch.rand(traj.shape[0], generator=gen) >= p).to(traj.device, traj.dtype)  # [B]
        return dict(batch, trajectory=traj * keep.view(-1, 1, 1, 1))

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        loss, _ = self._step(self._route_dropout(batch), "train", "train")
        self.log("train/loss_step", loss, on_step=True, on_epoch=False, prog_bar=True, batch_size=batch["bev"].shape[0])
        return loss

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        self._step(batch, "val", "val")

    def test_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        _, probs = self._step(batch, "test", self.eval_split)
        blind = None
        if self.blind_eval:
            blind = torch.sigmoid(self(blind_batch(batch)).float())  # [B,C,h,w]
            self.blind_iou.update(blind, batch["bev"])
            self.blind_grid_iou.update(blind, batch["bev"])
            self.blind_frame_table.add(batch, per_frame_iou(blind, batch["bev"], self.threshold))  # [B,C] per frame
        self.frame_table.add(batch, per_frame_iou(probs, batch["bev"], self.threshold))
        self.grid_iou.update(probs, batch["bev"])

    def predict_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        """Probabilities ``[B,C,h,w]``."""
        return torch.sigmoid(self(batch))

    # ------------------------------------------------------------------------------------------- epoch ends
    def _log_iou(self, split: str, prefix: str) -> None:
        """Log the split's epoch metrics: ``{prefix}/loss``, ``loss_<channel>`` and ``iou_<channel>``, each computed
        once from metric state reduced over the DDP ranks (so ``val/loss``, which picks best.ckpt, is the whole
        validation set's on every rank), then reset."""
        losses = self.losses[f"{split}_loss"]
        if int(losses.weight.item()) > 0 or torch.distributed.is_available() and torch.distributed.is_initialized():
            mean = losses.compute()  # [1+C], synced over the ranks here
            self.log(f"{prefix}/loss", mean[0], prog_bar=split != "train")
            self.log_dict({f"{prefix}/loss_{c}": mean[1 + i] for i, c in enumerate(self.channels)})
        losses.reset()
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
            self.losses["val_loss"].reset()

    def on_test_epoch_start(self) -> None:
        self.frame_table = FrameIoUTable(self.channels)
        self.blind_frame_table = FrameIoUTable(self.channels)
        self.iou["test_iou"].reset()
        self.losses["test_loss"].reset()
        self.grid_iou.reset()
        self.blind_iou.reset()
        self.blind_grid_iou.reset()
        self.threshold_curve = self.blind_threshold_curve = None

    def on_test_epoch_end(self) -> None:
        values = self.iou["test_iou"].compute()
        self._log_iou("test", self.eval_split)
        self.threshold_curve = self.grid_iou.compute().cpu()  # [T,C]
        self.grid_iou.reset()
        if self.blind_eval:
            blind = self.blind_iou.compute()
            split = self.eval_split
            self.log_dict({f"{split}/blind/{k}": v for k, v in blind.items()})
            self.log_dict({f"{split}/vision_gain/{k}": values[k] - v for k, v in blind.items()})
            self.blind_threshold_curve = self.blind_grid_iou.compute().cpu()  # [T,C]
            self.blind_iou.reset()
            self.blind_grid_iou.reset()

    # ------------------------------------------------------------------------------------------- optimisation
    def on_train_epoch_start(self) -> None:
        """``model.backbone_bn = frozen``: the backbone's BatchNorms back in eval mode (Lightning puts the whole
        module in train mode before every epoch)."""
        if self.cfg.model.backbone_bn == "frozen":
            for bb in backbones(self.net):
                for m in bb.modules():
                    if isinstance(m, nn.modules.batchnorm._BatchNorm):
                        m.eval()

    def _param_groups(self) -> list[dict[str, Any]]:
        """One group (lr) for everything but the backbones, one (lr x ``train.backbone_lr_scale``) for them; a
        frozen BatchNorm's affine parameters train in neither."""
        t = self.cfg.train
        frozen_bn = self.cfg.model.backbone_bn == "frozen"
        if float(t.backbone_lr_scale) == 1.0 and not frozen_bn:
            return [{"params": list(self.parameters()), "lr": float(t.lr)}]  # the study: one group
        bb_params, skip = [], set()
        for bb in backbones(self.net):
            for m in bb.modules():
                if frozen_bn and isinstance(m, nn.modules.batchnorm._BatchNorm):
                    for p in m.parameters(recurse=False):
                        p.requires_grad_(False)
                        skip.add(id(p))
            bb_params += [p for p in bb.parameters() if id(p) not in skip]
        ids = {id(p) for p in bb_params} | skip
        rest = [p for p in self.parameters() if id(p) not in ids]
        groups = [{"params": rest, "lr": float(t.lr)}]
        if bb_params:
            groups.append({"params": bb_params, "lr": float(t.lr) * float(t.backbone_lr_scale)})
        return groups

    def configure_optimizers(self):
        """AdamW(lr, weight_decay) + OneCycleLR over all training steps, stepped per iteration (official CVT); the
        backbone's peak rate is lr x ``train.backbone_lr_scale`` (1: the study)."""
        t = self.cfg.train
        for key in ("lr", "pct_start", "div_factor", "final_div_factor"):
            if not float(getattr(t, key)) > 0:
                raise BevbenchError(f"must be > 0, got {getattr(t, key)!r}", field=f"train.{key}")
        if not t.pct_start < 1:
            raise BevbenchError(f"must be < 1, got {t.pct_start!r}", field="train.pct_start")
        groups = self._param_groups()
        optimizer = torch.optim.AdamW(groups, lr=t.lr, weight_decay=t.weight_decay)
        total = self.trainer.estimated_stepping_batches
        if not (0 < total < float("inf")):
            raise BevbenchError(f"cannot size the OneCycle schedule: {total} training steps", field="train.epochs/max_steps")
        scheduler = torch.optim.lr_scheduler.OneCycleLR(
            optimizer,
            max_lr=[g["lr"] for g in groups],
            total_steps=int(total),
            pct_start=t.pct_start,
            div_factor=t.div_factor,
            final_div_factor=t.final_div_factor,
            cycle_momentum=False,
        )
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step", "frequency": 1}}


def load_checkpoint(path: str | Path, net: nn.Module | None = None, map_location: str | torch.device = "cpu") -> BevModule:
    """A :class:`BevModule` from a checkpoint read with ``torch.load(weights_only=True)`` (eval mode).

    ``net`` is the (untrained) network to load the weights into; ``None`` rebuilds it from the saved config, with
    random backbone weights (the checkpoint holds the trained ones: no weights file, hub or wheel is needed).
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
    module = BevModule(config, net=net, init_weights=False)
    module.load_state_dict(state)
    return module.eval()
