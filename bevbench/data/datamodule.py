"""``BevDataModule``: the dataset folder as train / val / test DataLoaders of the one batch dict.

Splits are ``town:route`` lists (``cfg.loader.train`` = ``"Town01:01-09"``, ``val`` = ``"Town01:00"``,
``test`` = ``"Town02:00-09"`` by default); :meth:`BevDataModule.dataloader_for` gives a loader for any other
list. Cameras come from :func:`camera_names` (``loader.cameras`` 3 | 4 or ``loader.camera_names``). Training
loaders shuffle (or, with ``loader.resample = "segment"``, draw with inverse-frequency weights per segment
label) and apply the photometric augmentation; evaluation loaders do neither and keep frame order.
"""
from __future__ import annotations

import logging
import math
import zlib
from collections import Counter
from pathlib import Path
from typing import Any, Sequence

import lightning as L
import torch
from torch.utils.data import ConcatDataset, DataLoader, WeightedRandomSampler

from bevbench.config import CAMERA_LAYOUTS, Config, LoaderConfig, parse_route_list
from bevbench.data import format as fmt
from bevbench.data.augment import build_augment, derive_seed, seed_transforms, seed_worker
from bevbench.data.dataset import IMAGENET, Normalisation, RouteDataset, collate_batch, finalize_batch, image_normalisation
from bevbench.errors import BevbenchError

log = logging.getLogger(__name__)

RESAMPLE_MODES = ("none", "segment")


def camera_names(loader_cfg: LoaderConfig) -> list[str]:
    """Camera names to load: ``loader.camera_names`` when given, else the layout of ``loader.cameras``.

    3 -> left, front, right; 4 -> left, front, right, rear. Unknown layouts, empty or duplicate names are a
    :class:`BevbenchError` naming the config key (names are checked against each route's calibration later).
    """
    names = [str(n).strip() for n in (loader_cfg.camera_names or []) if str(n).strip()]
    if names:
        if len(set(names)) != len(names):
            raise BevbenchError(f"duplicate camera names {names}", field="loader.camera_names")
        return names
    if loader_cfg.cameras not in CAMERA_LAYOUTS:
        raise BevbenchError(
            f"no camera layout {loader_cfg.cameras!r}; valid: {', '.join(map(str, CAMERA_LAYOUTS))} (or set loader.camera_names)",
            field="loader.cameras",
        )
    return list(CAMERA_LAYOUTS[loader_cfg.cameras])


class SplitDataset(ConcatDataset):
    """The routes of one split concatenated; ``segments`` [len] gives each sample's segment label."""

    def __init__(self, spec: str, routes: list[RouteDataset]):
        super().__init__(routes)
        self.spec = spec
        self.routes = routes
        self.segments: list[str] = [s for r in routes for s in r.segments]
        self.skipped = sum(r.skipped for r in routes)

    def __repr__(self) -> str:
        return f"SplitDataset({self.spec!r}, {len(self.routes)} routes, {len(self)} frames)"


def segment_weights(segments: Sequence[str]) -> torch.Tensor:
    """Inverse-frequency sampling weight per sample, float64 [len(segments)]: each label gets equal total mass."""
    counts = Counter(segments)
    return torch.tensor([1.0 / counts[s] for s in segments], dtype=torch.float64)


def segment_sampler(segments: Sequence[str], generator: torch.Generator, num_samples: int | None = None) -> WeightedRandomSampler:
    """``WeightedRandomSampler`` (with replacement) that draws each segment label equally often on average."""
    return WeightedRandomSampler(segment_weights(segments), num_samples=num_samples or len(segments), replacement=True, generator=generator)


class BevDataLoader(DataLoader):
    """A ``DataLoader`` whose iterator applies :func:`finalize_batch` to each batch in the consuming process.

    Workers collate uint8 tensors (``RouteDataset(raw=True)``); the conversion to normalised float happens
    once per batch here, with ``normalisation`` = (mean, std) of the model's images. Everything else (``len``,
    samplers, persistent workers, Lightning's re-instantiation for distributed samplers, which passes
    ``normalisation`` on from the attribute of that name) is the plain DataLoader's.
    """

    def __init__(self, *args, normalisation: Normalisation = IMAGENET, **kwargs):
        super().__init__(*args, **kwargs)
        self.normalisation = normalisation

    def __iter__(self):
        for batch in super().__iter__():
            yield finalize_batch(batch, self.normalisation)


def _spec_seed(seed: int, spec: str) -> int:
    return (int(seed) * 1_000_003 + zlib.crc32(spec.encode())) % (2**63)


class BevDataModule(L.LightningDataModule):
    """Train / val / test loaders from ``cfg.loader`` over the dataset at ``data_dir`` (module docstring).

    Uses ``cfg.loader`` (splits, cameras / camera_names, image_height / image_width, batch_size, workers,
    augment, resample, skip_bad, verify), ``cfg.bev`` (must match the dataset's grid; ``bev.channels`` must be
    stored in it) and ``cfg.train.seed``.
    """

    def __init__(self, cfg: Config, data_dir: str | Path):
        super().__init__()
        self.cfg = cfg
        self.data_dir = Path(data_dir)
        lc = cfg.loader
        self.cameras = camera_names(lc)
        self.image_size = (int(lc.image_height), int(lc.image_width))
        if min(self.image_size) <= 0:
            raise BevbenchError(f"image size must be positive, got {self.image_size}", field="loader.image_height/image_width")
        if lc.batch_size <= 0:
            raise BevbenchError(f"must be positive, got {lc.batch_size}", field="loader.batch_size")
        if lc.workers < 0:
            raise BevbenchError(f"must be >= 0, got {lc.workers}", field="loader.workers")
        if lc.resample not in RESAMPLE_MODES:
            raise BevbenchError(f"unknown mode {lc.resample!r}; valid: {', '.join(RESAMPLE_MODES)}", field="loader.resample")
        self.batch_size = int(lc.batch_size)
        #: (mean, std) of the camera images: the model's, which follows its backbone weights (``model.image_mean``)
        self.normalisation = image_normalisation(cfg.model)
        self._manifest: dict[str, Any] | None = None
        self._datasets: dict[tuple[str, bool], SplitDataset] = {}
        self._augment = None

    # ------------------------------------------------------------------------------------------- datasets
    @property
    def manifest(self) -> dict[str, Any]:
        """The dataset's ``dataset.json`` (validated against ``cfg.bev`` on first access)."""
        if self._manifest is None:
            manifest = fmt.read_manifest(self.data_dir)
            self._check_bev(manifest)
            self._manifest = manifest
        return self._manifest

    def _check_bev(self, manifest: dict[str, Any]) -> None:
        path = self.data_dir / fmt.MANIFEST
        bev = manifest.get("bev")
        if not isinstance(bev, dict):
            raise BevbenchError("missing bev grid", path=path, field="bev")
        b = self.cfg.bev
        fmt.require_channels(fmt.manifest_bev_channels(manifest, path), b.channels, path)
        for key, want in (("height", b.height), ("width", b.width), ("resolution", b.resolution), ("ego_offset_px", b.ego_offset_px)):
            have = bev.get(key)
            if not isinstance(have, (int, float)) or not math.isclose(float(have), float(want), rel_tol=1e-6, abs_tol=1e-9):
                raise BevbenchError(
                    f"dataset has {have!r}, config bev.{key} is {want!r} (use the preset the data was generated with)",
                    path=path,
                    field=f"bev.{key}",
                )

    def split_dataset(self, spec: str, train: bool = False, field: str = "routes") -> SplitDataset:
        """All routes of a ``town:route`` list as one dataset (augmented when ``train`` and ``loader.augment``)."""
        key = (spec, bool(train))
        if key in self._datasets:
            return self._datasets[key]
        available: dict[str, list[int]] = {}
        for t, r in fmt.list_routes(self.data_dir):  # for Town:all
            available.setdefault(t, []).append(r)
        routes = parse_route_list(spec, available, field=field)
        if not routes:
            raise BevbenchError(f"empty route list {spec!r}", field=field)
        manifest = self.manifest
        transform = None
        if train and self.cfg.loader.augment:
            if self._augment is None:
                self._augment = build_augment(True, seed=self.cfg.train.seed)
            transform = self._augment
        missing = [f"{t}:{r:02d}" for t, r in routes if not fmt.route_dir(self.data_dir, t, r).is_dir()]
        if missing:
            have = ", ".join(f"{t}:{r:02d}" for t, r in fmt.list_routes(self.data_dir)) or "none"
            raise BevbenchError(f"routes {', '.join(missing)} not in the dataset {self.data_dir} (it has: {have})", field=field)
        parts = [
            RouteDataset(
                self.data_dir, t, r, self.cameras, self.image_size, transform=transform, skip_bad=self.cfg.loader.skip_bad, manifest=manifest, raw=True,
                verify=self.cfg.loader.verify, channels=self.cfg.bev.channels,
            )
            for t, r in routes
        ]
        ds = SplitDataset(spec, parts)
        if len(ds) == 0:
            raise BevbenchError(f"no usable frames in {spec!r}", path=self.data_dir, field=field)
        if ds.skipped:
            log.warning("%s %r: skipped %d frames with bad files (%d remain)", field, spec, ds.skipped, len(ds))
        self._datasets[key] = ds
        return ds

    def setup(self, stage: str | None = None) -> None:
        """Build the datasets a stage needs (``fit``: train + val; ``validate``: val; ``test``: test)."""
        lc = self.cfg.loader
        if stage in (None, "fit"):
            self.split_dataset(lc.train, train=True, field="loader.train")
        if stage in (None, "fit", "validate"):
            self.split_dataset(lc.val, field="loader.val")
        if stage in (None, "test"):
            self.split_dataset(lc.test, field="loader.test")

    # ------------------------------------------------------------------------------------------- loaders
    def dataloader_for(self, spec: str, train: bool = False, field: str = "routes") -> BevDataLoader:
        """A DataLoader of batch dicts over any ``town:route`` list, e.g. ``"Town02:00-09"``.

        ``train=True``: augmentation (if ``loader.augment``), shuffling or segment resampling, ``drop_last``.
        ``train=False``: frames in order, no augmentation. Workers are persistent and seeded by
        :func:`bevbench.data.augment.seed_worker` from ``cfg.train.seed``.
        """
        ds = self.split_dataset(spec, train=train, field=field)
        lc = self.cfg.loader
        seed = _spec_seed(self.cfg.train.seed, spec) if not train else int(self.cfg.train.seed)
        generator = torch.Generator().manual_seed(seed)
        sampler, shuffle = None, False
        if train:
            if lc.resample == "segment":
                sampler = segment_sampler(ds.segments, generator)
                counts = Counter(ds.segments)
                log.info("segment resampling over %r: counts %s, each drawn ~%.0f times per epoch", spec, dict(counts), len(ds) / len(counts))
            else:
                shuffle = True
        workers = int(lc.workers)
        if workers == 0 and train:
            seed_transforms(ds, derive_seed(seed))  # main-process loading: seed the augmentation here
        return BevDataLoader(
            ds,
            batch_size=self.batch_size,
            shuffle=shuffle,
            sampler=sampler,
            num_workers=workers,
            collate_fn=collate_batch,
            worker_init_fn=seed_worker if workers > 0 else None,
            generator=generator,
            persistent_workers=workers > 0,
            prefetch_factor=4 if workers > 0 else None,
            pin_memory=torch.cuda.is_available(),
            drop_last=train and len(ds) > self.batch_size,
            normalisation=self.normalisation,
        )

    def train_dataloader(self) -> DataLoader:
        return self.dataloader_for(self.cfg.loader.train, train=True, field="loader.train")

    def val_dataloader(self) -> DataLoader:
        return self.dataloader_for(self.cfg.loader.val, field="loader.val")

    def test_dataloader(self) -> DataLoader:
        return self.dataloader_for(self.cfg.loader.test, field="loader.test")

    def predict_dataloader(self) -> DataLoader:
        return self.dataloader_for(self.cfg.loader.test, field="loader.test")
