"""Evaluate loaded models (the children of a sweep) under the corruption catalogue on one town: the passes.

One loader walks the frames once per *pass*; each batch is fed to every model (each loaded once):

* **pass 0, clean images**: the clean evaluation plus every sensor and calibration instance, which only change
  one model's batch (:func:`bevbench.robustness.ops.apply_instance`). For the CVT a
  :class:`~bevbench.robustness.cache.FeatureCache` reuses the backbone features of unchanged and black images,
  so these instances cost little more than the network after the backbone; on the CPU a
  :class:`~bevbench.robustness.attention.PartialAttentionCache` also re-uses the CVT's first-scale attention over
  the cameras a sensor instance (or the blind reference) leaves unchanged.
* **one pass per image corruption and severity**: the albumentations corruption is applied in the loader
  workers (:class:`~bevbench.robustness.loader.PassDataset`), the same corrupted frames for every model.
* **one pass per rendered scene shift**: the same frames from the re-rendered dataset.

Before the passes each model is probed on one batch: a model whose output does not change when K and E are
perturbed (the UNet, which takes no calibration) gets its clean prediction for the calibration instances; a
model that cannot run with one camera fewer (the UNet stacks a fixed number of cameras) has ``camera-removed``
reported as not applicable, never zero-filled. IoU is dataset-level per channel (``BevIoU``, torchmetrics) over
the chosen frames, at each model's own threshold.

Each model is scored on its own ``bev.channels`` (road, lane, route, then optional vehicle / pedestrian): the
loader reads the union of the models' channels once (:func:`~bevbench.robustness.channels.union_channels`; the dataset must store them,
:func:`~bevbench.robustness.channels.check_stored_channels`) and :func:`_model_batch` hands each model its own (``LoadedModel.bev_index``).

Each model also gets the images in its own normalisation (``LoadedModel.norm``, the (mean, std) of its backbone's
weights: :func:`bevbench.data.dataset.image_normalisation`): the loader's uint8 images (corrupted there) are
normalised once per batch with the normalisation most models share (:func:`loader_normalisation`), and a model
with other statistics gets them through the exact affine map between the two (:func:`renormalise`, once per batch
and normalisation). Its black images (``camera-crash``, ``frame-lost``) are RGB 0 in its own normalisation; the
blind reference is the mean image (zeros after normalising) as in ``evaluate``'s blind pass.

Speed options (docs/robustness.md, Speed): ``fold`` folds each model's BatchNorms into the convolutions before
anything runs (:func:`bevbench.models.fold.fold_batchnorm`, same logits to 1e-4), ``precision="bf16-mixed"``
runs every forward under bf16 autocast, ``engine="openvino"`` runs the backbones of the networks with a per-image
encoder (``encode_images``: the CVT, lift) in OpenVINO Runtime on the CPU (:mod:`bevbench.robustness.engine`),
``encoder_batch`` caps the images per encoder call (either engine; same module), ``device`` is where the
forwards run (a CUDA device for ``--accelerator gpu``: :mod:`bevbench.robustness.device`), and ``devices`` > 1
splits the frames' batches over that many processes (:mod:`bevbench.robustness.parallel`: ``shard`` and
``reduce`` here).
"""
from __future__ import annotations

import copy
import functools
from collections import Counter
import resource
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import pandas as pd
import torch

from bevbench.data import format as fmt
from bevbench.data.dataset import IMAGENET, Normalisation
from bevbench.errors import BevbenchError
from bevbench.robustness import catalogue as cat
from bevbench.robustness.attention import PartialAttentionCache, attach_attention, detach_attention
from bevbench.robustness.cache import FeatureCache, attach
from bevbench.robustness.channels import check_stored_channels, union_channels
from bevbench.robustness.device import PRECISIONS, autocast, check_precision, module_device, to_device  # noqa: F401
from bevbench.robustness.engine import ENCODER_BATCH, apply_engine, check_encoder_batch, check_engine, detach
from bevbench.robustness.loader import PassDataset, collate_passes, frame_ids, frame_subset, worker_init
from bevbench.robustness.ops import apply_instance, translation_error, yaw_error

CHANNEL_NAMES = tuple(fmt.CHANNELS)  # the study's three, first in every model's channel list


def _never() -> bool:
    return False


@dataclass
class LoadedModel:
    """One child of the sweep, loaded once: its network, cameras (and their positions in the loaded set)."""

    label: str
    run_id: str
    module: Any
    cameras: list[str]
    threshold: float
    index: list[int] = field(default_factory=list)  # positions of ``cameras`` in the loader's camera list
    channels: list[str] = field(default_factory=lambda: list(CHANNEL_NAMES))  # its ``bev.channels`` (road, lane, route, ...)
    bev_index: list[int] = field(default_factory=list)  # positions of ``channels`` in the loader's BEV channel list
    cache: FeatureCache | None = None
    attention: PartialAttentionCache | None = None  # the CVT's first-scale partials (CPU only; attention.py)
    calibration_free: bool = False  # output unchanged under perturbed K and E (checked on a batch)
    fixed_cameras: str = ""  # why the model cannot run with fewer cameras ("" = it can)
    norm: Normalisation | None = None  # (mean, std) of its images; None: image_normalisation of its config

    def __post_init__(self):
        if self.norm is None:
            from bevbench.data.dataset import image_normalisation

            cfg = getattr(self.module, "cfg", None)
            self.norm = image_normalisation(cfg.model) if cfg is not None else IMAGENET
        self.norm = (tuple(float(v) for v in self.norm[0]), tuple(float(v) for v in self.norm[1]))


@dataclass
class Pass:
    """One walk over the frames: ``kind`` clean | image | scene, its dataset index and corruption."""

    kind: str
    data: int = 0
    corruption: str = "clean"
    severity: int = 0
    seconds: float = 0.0  # model time in the main process (wall)



# ----------------------------------------------------------------------------------------------- normalisation
def loader_normalisation(models: list[LoadedModel]) -> Normalisation:
    """The normalisation the loader's images get: the one most models share (the first in model order on a tie),
    so that only the others need :func:`renormalise`."""
    counts = Counter(m.norm for m in models)
    return max(counts, key=lambda n: (counts[n], -[m.norm for m in models].index(n))) if models else IMAGENET


def renormalise(images: torch.Tensor, src: Normalisation, dst: Normalisation) -> torch.Tensor:
    """``images`` [...,3,H,W] normalised with ``src`` = (mean, std) as normalised with ``dst``: the exact affine map
    ``x_dst = x_src * (s_src / s_dst) + (m_src - m_dst) / s_dst`` (coefficients in float64), ``images`` itself
    when the two are the same."""
    if src == dst:
        return images
    m0, s0, m1, s1 = (torch.tensor(v, dtype=torch.float64) for v in (*src, *dst))
    scale = (s0 / s1).to(images.dtype).view(3, 1, 1).to(images.device)  # [3,1,1]
    shift = ((m0 - m1) / s1).to(images.dtype).view(3, 1, 1).to(images.device)  # [3,1,1]
    return images * scale + shift  # [...,3,H,W]


# ----------------------------------------------------------------------------------------------- probing
def _model_batch(batch: dict[str, Any], m: LoadedModel, images: torch.Tensor | None = None) -> dict[str, Any]:
    """Model ``m``'s batch: its cameras (``m.index``) and BEV channels (``m.bev_index``) of the loader's ``batch``,
    images from ``images`` (the batch's images in ``m``'s normalisation, :func:`renormalise`) when given."""
    images = batch["images"] if images is None else images  # [B,N_all,3,H,W]
    idx = torch.tensor(m.index, device=images.device)
    out = {k: batch[k] for k in ("trajectory", "town", "route", "frame", "segment")}
    same = not m.bev_index or m.bev_index == list(range(batch["bev"].shape[1]))  # no index set: the loader's channels
    out["bev"] = batch["bev"] if same else batch["bev"].index_select(1, torch.tensor(m.bev_index, dtype=torch.long,
                                                                                       device=batch["bev"].device))  # [B,C_m,h,w]
    out["images"] = images.index_select(1, idx)  # [B,N,3,H,W]
    for k in ("intrinsics", "extrinsics"):
        out[k] = batch[k].index_select(1, idx.to(batch[k].device))
    return out


def _per_norm(batch: dict[str, Any], models: list[LoadedModel], src: Normalisation) -> dict[Normalisation, torch.Tensor]:
    """The batch's images (normalised with ``src``) in each normalisation the ``models`` use, each computed once."""
    out = {src: batch["images"]}
    for m in models:
        if m.norm not in out:
            out[m.norm] = renormalise(batch["images"], src, m.norm)  # [B,N,3,H,W]
    return out


@torch.inference_mode()
def probe(m: LoadedModel, batch: dict[str, Any], images: torch.Tensor | None = None) -> None:
    """Set ``m.calibration_free`` (same output under a 30 deg / 1 m / 1.5x-focal calibration change) and
    ``m.fixed_cameras`` (the reason the model cannot run with one camera fewer, "" if it can). ``images``: the
    batch's images in ``m``'s normalisation (default the batch's own)."""
    mb = _model_batch(batch, m, images)
    ref = m.module(mb)
    K = mb["intrinsics"]
    bent = dict(mb, extrinsics=translation_error(yaw_error(mb["extrinsics"], m.cameras, 30.0), m.cameras, 1.0),
                intrinsics=K * torch.tensor([1.5, 1.5, 1.0], dtype=K.dtype, device=K.device).view(3, 1))
    m.calibration_free = bool(torch.equal(ref, m.module(bent)))
    if len(m.cameras) > 1:
        fewer = apply_instance(mb, m.cameras, cat.Instance("camera-removed", 1, (m.cameras[0],)), norm=m.norm)
        try:
            m.module(fewer)
        except (BevbenchError, RuntimeError) as exc:
            m.fixed_cameras = f"{m.module.cfg.model.name} takes exactly {len(m.cameras)} cameras in a fixed order ({exc})"


def plan(models: list[LoadedModel], sel: cat.Selection) -> tuple[list[Pass], dict[str, list[list[cat.Instance]]], list[tuple[str, int, str]]]:
    """Passes, and per model the instances of each pass; scene passes refer to ``scenes`` [(name, sev, dir)]."""
    passes = [Pass("clean")]
    for name in sel.corruptions:
        if cat.CATALOGUE[name].group == "image":
            passes += [Pass("image", 0, name, s) for s in sel.severities]
    scenes = [(n, s, d) for (n, s), d in sorted(sel.scenes.items(), key=lambda kv: (list(cat.CATALOGUE).index(kv[0][0]), kv[0][1]))]
    passes += [Pass("scene", i + 1, n, s) for i, (n, s, _) in enumerate(scenes)]
    per_model: dict[str, list[list[cat.Instance]]] = {}
    for m in models:
        lists: list[list[cat.Instance]] = []
        for p in passes:
            if p.kind == "clean":
                insts = [cat.CLEAN, cat.BLIND]
                for name in sel.corruptions:
                    if name in cat.BATCH_KINDS:
                        for s in sel.severities:
                            insts += cat.plan_instances(name, s, m.cameras, sel.camera, m.fixed_cameras)
            else:
                insts = [cat.Instance(p.corruption, p.severity)]
            lists.append(insts)
        per_model[m.label] = lists
    return passes, per_model, scenes


# ----------------------------------------------------------------------------------------------- main
def _detached_after(fn):
    """Decorator of :func:`evaluate_models`: whether it returns or raises (a bad ``--scene`` folder is found after
    the engines are applied), every model's network is left as it came, without the feature cache or the engine
    (:func:`~bevbench.robustness.engine.detach`: an OpenVINO encoder is closed), on the device it came on (a GPU run
    moves it back), and ``LoadedModel.cache`` is None."""

    @functools.wraps(fn)
    def run(models: list[LoadedModel], *args, **kwargs):
        where = [module_device(m.module) for m in models]
        try:
            return fn(models, *args, **kwargs)
        finally:
            for m, dev in zip(models, where):
                detach_attention(m.module.net)
                detach(m.module.net)
                m.cache = m.attention = None
                if module_device(m.module) != dev:
                    m.module.to(dev)

    return run


def _walk(loader, batches, passes, models, per_model, metrics, norm, device, precision, seed, progress, town) -> int:
    """The passes: every batch of ``loader`` (``batches`` long) to every model and its instances of the batch's
    pass, each prediction into its metric; returns the number of forwards run."""
    from rich.progress import Progress

    from bevbench.data.dataset import finalize_batch

    n_forward = 0
    with Progress(disable=not progress, transient=True) as bar, torch.inference_mode(), autocast(precision, device):
        task = bar.add_task(f"robustness {town}", total=len(batches))
        for batch in loader:
            p = batch.pop("pass")[0]
            t0 = time.perf_counter()
            batch = finalize_batch(to_device(batch, device), norm)
            images = _per_norm(batch, models, norm)  # the images in each model's normalisation
            for m in models:
                mb = _model_batch(batch, m, images[m.norm])
                tgt = mb["bev"] == 1  # [B,C_m,h,w]: checked and counted once for all of the model's instances
                if bool((tgt != (mb["bev"] != 0)).any()):
                    raise BevbenchError("BEV targets must be 0 or 1", field="bev")
                positives = tgt.sum(dim=(0, 2, 3))  # [C_m]
                if m.cache is not None:
                    m.cache.enabled = passes[p].kind == "clean"
                clean_probs = None
                for inst in per_model[m.label][p]:
                    if not inst.applicable:
                        continue
                    if inst.group == "calibration" and m.calibration_free and clean_probs is not None:
                        probs = clean_probs
                    else:
                        if m.attention is not None:  # partials only where other instances re-use them (attention.py)
                            m.attention.enabled = inst.group != "calibration"
                        probs = torch.sigmoid(m.module(apply_instance(mb, m.cameras, inst, seed, m.norm)).float())  # [B,C_m,h,w]
                        n_forward += 1
                    if inst.corruption == "clean":
                        clean_probs = probs
                    if bool(torch.isnan(probs).any()):
                        raise BevbenchError(f"{m.label}: NaN predictions under {inst.key}", field="checkpoint")
                    metrics[(m.label, inst)].update_counts(probs > m.threshold, tgt, positives)
                if m.cache is not None:
                    m.cache.clear()
                if m.attention is not None:
                    m.attention.clear()
            passes[p].seconds += time.perf_counter() - t0
            bar.update(task, advance=1, description=f"robustness {town}: {passes[p].corruption} {passes[p].severity or ''}")
    return n_forward


def share(batches: list[list[tuple[int, int]]], shard: tuple[int, int]) -> list[list[tuple[int, int]]]:
    """Rank ``shard[0]``'s batches of ``shard[1]`` ranks: each batch in turn to the rank with the fewest frames of
    that batch's pass so far, then the fewest frames of all passes, then the lowest rank. So every pass (the clean
    one, with its dozens of instances, costs as much as a dozen image passes) is split evenly to one batch, and
    the short last batch of each pass goes to the rank behind. The same on every rank; every batch in one process."""
    rank, world = (int(v) for v in shard)
    in_pass: dict[int, list[int]] = {}
    total = [0] * world
    mine = []
    for b in batches:
        load = in_pass.setdefault(b[0][0], [0] * world)
        r = min(range(world), key=lambda i: (load[i], total[i], i))
        load[r] += len(b)
        total[r] += len(b)
        if r == rank:
            mine.append(b)
    return mine


def _reduce_counts(metrics: dict, reduce, error: BaseException | None) -> None:
    """Every metric's ``tp``, ``fp``, ``fn`` counts replaced by their sums over the ranks: one flat int64 tensor
    through ``reduce`` (which raises when this rank's or another rank's ``error`` is set)."""
    states = [getattr(m, k) for m in metrics.values() for k in ("tp", "fp", "fn")]
    flat = torch.cat([t.reshape(-1) for t in states]) if states else torch.zeros(0, dtype=torch.int64)  # [S]
    total = reduce(flat, error).to(flat.device)  # [S]
    a = 0
    for t in states:
        t.copy_(total[a: a + t.numel()].view_as(t))
        a += t.numel()


@_detached_after
def evaluate_models(
    models: list[LoadedModel],
    data: str | Path,
    town: str,
    sel: cat.Selection,
    *,
    frames: int = 0,
    seed: int = 0,
    batch_size: int = 8,
    workers: int = 2,
    progress: bool = False,
    fold: bool = True,
    precision: str = "32-true",
    engine: str = "torch",
    encoder_batch: int = ENCODER_BATCH,
    device: str | torch.device = "cpu",
    shard: tuple[int, int] = (0, 1),
    attention_cache: bool = True,
    reduce: Callable[[torch.Tensor, BaseException | None], torch.Tensor] | None = None,
) -> tuple[pd.DataFrame, dict[str, Any], list[str], int]:
    """Evaluate loaded ``models`` on every route of ``town`` in ``data`` under ``sel``; ``fold`` folds their
    BatchNorms first (in place), ``precision`` "bf16-mixed" runs the forwards under bf16 autocast, ``engine``
    "openvino" runs the image encoders (networks with ``encode_images``) in OpenVINO on the CPU, and with
    ``encoder_batch`` > 0 (either engine) they run on at most that many images per call
    (:mod:`bevbench.robustness.engine`, in place, undone at the end). ``device``: where the forwards run (the
    models are moved there and back; a CUDA device only with ``engine="torch"``). ``shard`` = (rank, world):
    evaluate only this rank's share of the run's batches (:func:`share`: every model, every pass; the batches are
    the same in any world), then ``reduce(counts, error)`` sums the flat int64 tensor of every metric's counts
    over the ranks (:mod:`bevbench.robustness.parallel`; the IoUs are then those of one process, to the bit) and
    raises on every rank when ``error`` (this rank's exception in the loop, else None) or another rank's is set.
    ``attention_cache`` False: the CVT's first cross-view attention is not cached (:mod:`~bevbench.robustness.attention`;
    the benchmark's baseline).

    Returns (rows: one per model, instance and camera variant with ``iou_<channel>``; runtime; notes; frames).
    """
    from bevbench.models.fold import fold_batchnorm

    from bevbench.config import parse_route_list
    from bevbench.data.datamodule import BevDataModule
    from bevbench.data.dataset import finalize_batch
    from bevbench.training.metrics import BevIoU
    from bevbench.training.evaluation import routes_for

    if frames < 0:
        raise BevbenchError(f"must be >= 0, got {frames}", field="--frames")
    precision = check_precision(precision)
    engine = check_engine(engine)
    encoder_batch = check_encoder_batch(encoder_batch)
    device = torch.device(device)
    if device.type != "cpu" and engine != "torch":
        raise BevbenchError(f"--engine {engine} runs on the CPU only; use --engine torch on a GPU (or --accelerator cpu)",
                            field="--engine")
    if batch_size <= 0 or workers < 0:
        raise BevbenchError(f"batch size must be > 0 and workers >= 0, got {batch_size}, {workers}", field="--batch-size/--workers")
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    kids0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    spec = routes_for(data, town)
    first = fmt.route_dir(data, *parse_route_list(spec)[0])
    rig = list(fmt.read_calibration(first))
    if sel.camera is not None and sel.camera not in rig:
        raise BevbenchError(f"unknown camera {sel.camera!r}; the rig has: {', '.join(rig)}", path=first / fmt.CALIBRATION, field="--camera")
    notes: list[str] = []
    cams = [c for c in rig if any(c in m.cameras for m in models)]
    for m in models:
        m.index = [cams.index(c) for c in m.cameras]
    check_stored_channels(models, data, "--data")
    channels = union_channels(models)  # loaded once; each model gets its own channels (bev_index)
    for m in models:
        m.bev_index = [channels.index(c) for c in m.channels]
    cfg = copy.deepcopy(models[0].module.cfg)
    cfg.loader.camera_names = cams
    cfg.loader.skip_bad = False
    cfg.bev.channels = channels
    base = BevDataModule(cfg, data).split_dataset(spec, field="--town")
    subset = frame_subset(len(base), int(frames))
    all_ids = frame_ids(base)
    ids = [all_ids[i] for i in subset]

    norm = loader_normalisation(models)  # the loader's; the other models' images through renormalise()
    others = sorted({m.norm for m in models} - {norm})
    if others:
        notes.append(f"images normalised with mean {list(norm[0])}, std {list(norm[1])} (loader) and re-normalised exactly "
                     f"for {', '.join(m.label for m in models if m.norm != norm)} ({len(others)} other normalisation(s))")

    # probe each model on one batch, then plan the passes and instances
    sample = collate_passes([dict(base[int(i)], **{"pass": 0}) for i in subset[: min(batch_size, len(subset))]])
    sample = finalize_batch(to_device(sample, device), norm)
    folded = {m.label: fold_batchnorm(m.module.eval()) if fold else 0 for m in models}
    for m in models:
        m.module.to(device)
    t_engine = time.perf_counter()
    for m in models:
        note = apply_engine(m.label, m.module.net, engine, precision, torch.get_num_threads(), encoder_batch)
        if note:
            notes.append(note)
    engine_s = time.perf_counter() - t_engine
    sample_images = _per_norm(sample, models, norm)
    for m in models:
        with autocast(precision, device):
            probe(m, sample, sample_images[m.norm])
        m.cache = attach(m.module.net)
        if device.type == "cpu" and attention_cache:
            m.attention = attach_attention(m.module.net, m.cache)
    passes, per_model, scenes = plan(models, sel)
    bases = [torch.utils.data.Subset(base, subset.tolist())]
    for name, sev, folder in scenes:
        if not (Path(folder) / fmt.MANIFEST).is_file():
            raise BevbenchError("not a bevbench dataset (no dataset.json)", path=folder, field=f"--scene {name}")
        check_stored_channels(models, folder, f"--scene {name}")
        ds = BevDataModule(cfg, folder).split_dataset(spec, field=f"--scene {name}")
        sids = frame_ids(ds)
        if len(sids) != len(all_ids) or [sids[i] for i in subset] != ids:
            raise BevbenchError(f"its {town} frames differ from those of {data} (render it with the same preset, "
                                "routes and frame counts)", path=folder, field=f"--scene {name}")
        bases.append(torch.utils.data.Subset(ds, subset.tolist()))
    setup_s = time.perf_counter() - t_wall

    dataset = PassDataset(bases, passes, cams, seed)
    n = len(subset)
    batches = [[(p, int(i)) for i in range(a, min(a + batch_size, n))] for p in range(len(passes)) for a in range(0, n, batch_size)]
    batches = share(batches, shard)  # this process's share of every pass (all of it in one process)
    loader = torch.utils.data.DataLoader(
        dataset, batch_sampler=batches, num_workers=int(workers), collate_fn=collate_passes,
        worker_init_fn=worker_init if workers else None, prefetch_factor=2 if workers else None,
        pin_memory=device.type == "cuda",
    )
    metrics: dict[tuple[str, cat.Instance], BevIoU] = {}
    for m in models:
        for insts in per_model[m.label]:
            for inst in insts:
                if inst.applicable:
                    metrics[(m.label, inst)] = metric = BevIoU(m.threshold, m.channels).to(device)
                    # under --devices N the counts are summed once, explicitly (reduce): no torchmetrics all-reduce
                    metric.distributed_available_fn = _never
    n_forward = 0
    error: BaseException | None = None
    try:
        n_forward = _walk(loader, batches, passes, models, per_model, metrics, norm, device, precision, seed, progress, town)
    except Exception as exc:  # under a reduce every rank must reach it, or the others wait for this one forever
        if reduce is None:
            raise
        error = exc
    del loader
    if reduce is not None:
        _reduce_counts(metrics, reduce, error)
    kids1 = resource.getrusage(resource.RUSAGE_CHILDREN)

    rows = []
    for m in models:
        for insts in per_model[m.label]:
            for inst in insts:
                row = {"model": m.label, "run_id": m.run_id, "group": inst.group, "corruption": inst.corruption,
                       "severity": inst.severity, "variant": inst.variant_name, "applicable": inst.applicable, "note": inst.reason}
                if inst.applicable:
                    values = metrics[(m.label, inst)].compute()
                    row.update({f"iou_{c}": float(values[f"iou_{c}"]) for c in m.channels})
                    if inst.group == "calibration" and m.calibration_free:
                        row["note"] = "= clean: the model's output does not depend on K and E (checked on a batch)"
                else:
                    row.update({f"iou_{c}": float("nan") for c in m.channels})
                rows.append(row)
    for m in models:
        if m.fixed_cameras and "camera-removed" in sel.corruptions:
            notes.append(f"{m.label}: camera-removed not applicable: {m.fixed_cameras}")
        if m.calibration_free and any(cat.CATALOGUE[c].group == "calibration" for c in sel.corruptions):
            notes.append(f"{m.label}: calibration errors cannot change its output (it takes no K or E): its calibration rows equal clean")
    cpu_children = (kids1.ru_utime + kids1.ru_stime) - (kids0.ru_utime + kids0.ru_stime)
    runtime = {
        "wall_s": time.perf_counter() - t_wall,
        "setup_s": setup_s,
        "cpu_s": time.process_time() - t_cpu + cpu_children,
        "cpu_main_s": time.process_time() - t_cpu,
        "cpu_workers_s": cpu_children,
        "torch_threads": torch.get_num_threads(),
        "workers": int(workers),
        "batch_size": int(batch_size),
        "forward_calls": n_forward,
        "fold": bool(fold),
        "folded_batchnorms": folded,
        "precision": precision,
        "engine": engine,
        "encoder_batch": encoder_batch,
        "engine_setup_s": round(engine_s, 3),
        "accelerator": "gpu" if device.type == "cuda" else device.type,
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "normalisations": {m.label: {"mean": list(m.norm[0]), "std": list(m.norm[1])} for m in models},
        "devices": 1,
        "backbone_cache": {m.label: {"hits": m.cache.hits, "misses": m.cache.misses} for m in models if m.cache is not None},
        "attention_cache": {m.label: {"hits": m.attention.hits, "misses": m.attention.misses} for m in models if m.attention is not None},
        "passes": [{"kind": p.kind, "corruption": p.corruption, "severity": p.severity, "model_s": round(p.seconds, 3)} for p in passes],
    }
    return pd.DataFrame(rows), runtime, notes, n  # @_detached_after: the networks as they came (folded)
