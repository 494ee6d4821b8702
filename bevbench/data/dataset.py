"""A torch ``Dataset`` over one route folder of the dataset format v1 (``bevbench.data.format``).

A sample is the dict of DESIGN.md for one frame::

    images      float32 [N,3,H,W]  normalised RGB (the model's (mean, std), default ImageNet), cameras in the order asked for
    intrinsics  float32 [N,3,3]    K of each camera at the loaded size (H, W) (rescaled from the stored size)
    extrinsics  float32 [N,4,4]    E camera-to-ego (CARLA Transform.get_matrix)
    trajectory  float32 [1,h,w]    sparse route raster {0,1}
    bev         float32 [C,h,w]    targets {0,1}: the ``channels`` asked for (default road, lane, route)
    town str, route int, frame int, segment str

:func:`collate_batch` stacks samples into the batch dict (metadata as lists). Inside the DataModule the
workers send uint8 tensors (``raw=True``) and :func:`finalize_batch` converts each batch to the float dict
above in the consuming process: float images would be 4x the bytes through shared memory, which alone caps a
2-worker loader near 280 samples/s at the paper preset.

Checks: the cameras must exist in ``calibration.json``; each decoded image must have the calibration's width
and height; BEV and trajectory rasters must have the manifest's grid size; a missing or corrupt file is a
:class:`BevbenchError` naming it. With ``skip_bad=True`` frames with missing or empty files are dropped when
the dataset is built (one ``stat`` per file; on a route with ``checksums.csv`` every file is read and its
CRC32 compared instead, so bit rot that still decodes is dropped too) and a frame that fails to decode later
is replaced by the next good frame; both are logged with counts. With ``verify=True`` (``loader.verify``) every
read compares the bytes with the route's checksums (a CRC32 of bytes already in memory) and a changed file is
a :class:`BadFileError` like an undecodable one.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import torch

from bevbench.config.model import IMAGENET_MEAN, IMAGENET_STD
from bevbench.data import format as fmt
from bevbench.errors import BevbenchError
from bevbench.geometry import scale_intrinsics

log = logging.getLogger(__name__)

#: A normalisation of the camera images: (mean, std), RGB on [0, 1] values. The model's own is
#: :func:`image_normalisation` of its config (it follows the backbone's weights); IMAGENET is the default here
#: and what every run made before ``model.pretrained`` used.
Normalisation = tuple[tuple[float, ...], tuple[float, ...]]
IMAGENET: Normalisation = (tuple(IMAGENET_MEAN), tuple(IMAGENET_STD))


def image_normalisation(model_cfg: Any) -> Normalisation:
    """The (mean, std) the camera images of ``model_cfg`` (a ``ModelConfig``) are normalised with: its
    ``image_mean`` / ``image_std`` when set (a run fills them in when it starts), else those of its backbone's
    weights (timm's pretrained config: :func:`bevbench.models.pretrained.normalisation`)."""
    mean, std = list(getattr(model_cfg, "image_mean", []) or []), list(getattr(model_cfg, "image_std", []) or [])
    if len(mean) == 3 and len(std) == 3:
        return tuple(float(v) for v in mean), tuple(float(v) for v in std)
    from bevbench.models.pretrained import normalisation

    m, s = normalisation(model_cfg.backbone, getattr(model_cfg, "pretrained", "none"))
    return tuple(float(v) for v in m), tuple(float(v) for v in s)


class BadFileError(BevbenchError):
    """A missing, empty, unreadable or undecodable frame file (what ``skip_bad`` skips)."""


def _read_bytes(path: Path) -> bytes:
    try:
        with open(path, "rb") as fh:
            return fh.read()
    except FileNotFoundError:
        raise BadFileError("missing file", path=path) from None
    except OSError as exc:
        raise BadFileError(f"unreadable file ({exc})", path=path) from exc


def _mismatch(raw: bytes, expected: tuple[int, str] | None) -> str | None:
    """None when ``raw`` has the recorded ``(bytes, crc32)``; else the problem."""
    if expected is None:
        return f"no entry in {fmt.CHECKSUMS}"
    got = fmt.checksum_entry(raw)
    if got != tuple(expected):
        return f"checksum mismatch ({got[0]} bytes, crc32 {got[1]}; {fmt.CHECKSUMS} recorded {expected[0]} bytes, crc32 {expected[1]})"
    return None


def _decode(path: Path, flags: int, sums: dict[str, tuple[int, str]] | None = None, rel: str = "") -> np.ndarray:
    """Read and decode one image file (uint8, OpenCV channel order); missing/corrupt -> BadFileError. With
    ``sums`` (the route's checksums) the bytes must match entry ``rel`` first."""
    raw = _read_bytes(path)
    if sums is not None:
        problem = _mismatch(raw, sums.get(rel))
        if problem:
            raise BadFileError(f"{problem}: the file changed after it was written", path=path)
    data = np.frombuffer(raw, dtype=np.uint8)
    img = cv2.imdecode(data, flags) if data.size else None
    if img is None:
        raise BadFileError("corrupt or unreadable image", path=path)
    return img


def denormalize_images(images: torch.Tensor, norm: Normalisation = IMAGENET) -> torch.Tensor:
    """Inverse of the normalisation ``norm`` = (mean, std) of :func:`finalize_batch`: float [...,3,H,W] -> RGB float
    in 0..255 [...,3,H,W]."""
    mean = torch.tensor(norm[0], device=images.device).view(3, 1, 1) * 255.0  # [3,1,1]
    std = torch.tensor(norm[1], device=images.device).view(3, 1, 1) * 255.0  # [3,1,1]
    return images * std + mean


def resize_interpolation(src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> int:
    """OpenCV interpolation for resizing an image of ``src_hw`` to ``dst_hw`` (pixels).

    ``INTER_AREA`` (box filter, anti-aliased) when either axis shrinks below half; otherwise ``INTER_LINEAR``:
    at factors >= 0.5 bilinear already uses every input pixel, is within a box filter of width < 2 px of
    ``INTER_AREA``, and costs 0.045 ms instead of 0.23 ms per 256x144 -> 200x112 image (the paper preset).
    """
    sy, sx = dst_hw[0] / src_hw[0], dst_hw[1] / src_hw[1]
    return cv2.INTER_AREA if min(sx, sy) < 0.5 else cv2.INTER_LINEAR


class RouteDataset(torch.utils.data.Dataset):
    """All frames of one route folder ``root/<town>/route_<id:02d>`` as sample dicts (module docstring).

    Args:
        root: dataset root (holds ``dataset.json``).
        town, route_id: which route folder.
        cameras: camera names in the order wanted (a subset of the route's calibration).
        image_size: (H, W) pixels the images are resized to (intrinsics rescaled to match).
        transform: photometric augmentation: a callable on a list of RGB uint8 [H,W,3] images (one per
            camera) returning the same, e.g. :class:`bevbench.data.augment.PhotometricAugment`; or an
            albumentations ``Compose`` (applied to each image). ``None``: no augmentation.
        skip_bad: drop frames with missing/empty files (and, where the route has checksums, changed ones) and
            substitute undecodable ones instead of failing.
        verify: compare every file read with the route's ``checksums.csv`` (``loader.verify``); a route without
            checksums (older dataset) is read unverified, with one warning.
        manifest: the already-read ``dataset.json`` (read from ``root`` when ``None``).
        channels: BEV target channels in order (``bev.channels``; default road, lane, route); each must be in the
            manifest's ``bev_channels`` (one-line error naming dataset.json otherwise).
        normalisation: (mean, std) of the float images (not ``raw``): the model's (:func:`image_normalisation`).
        raw: return images, bev and trajectory as uint8 (images [N,H,W,3] RGB as decoded, rasters {0,1}) and leave
            :func:`finalize_batch` to the consumer: what the DataModule's workers do, so that 4x fewer bytes
            cross process boundaries; the DataModule's loaders finalise once per batch.
    """

    def __init__(
        self,
        root: str | Path,
        town: str,
        route_id: int,
        cameras: list[str],
        image_size: tuple[int, int],
        transform: Callable | None = None,
        skip_bad: bool = False,
        *,
        manifest: dict[str, Any] | None = None,
        raw: bool = False,
        verify: bool = False,
        channels=None,
        normalisation: Normalisation = IMAGENET,
    ):
        self.root = Path(root)
        self.town = str(town)
        self.route_id = int(route_id)
        self.cameras = list(cameras)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.transform = transform
        self.skip_bad = bool(skip_bad)
        self.raw = bool(raw)
        self.verify = bool(verify)
        self.normalisation = normalisation
        self.rdir = fmt.route_dir(self.root, self.town, self.route_id)
        if not self.cameras:
            raise BevbenchError("no cameras selected", field="loader.camera_names")
        if len(set(self.cameras)) != len(self.cameras):
            raise BevbenchError(f"duplicate camera names {self.cameras}", field="loader.camera_names")
        if self.image_size[0] <= 0 or self.image_size[1] <= 0:
            raise BevbenchError(f"image size must be positive, got {self.image_size}", field="loader.image_height")
        if not self.rdir.is_dir():
            raise BevbenchError("route folder not found in the dataset", path=self.rdir)

        manifest = fmt.read_manifest(self.root) if manifest is None else manifest
        self.bev_hw = _manifest_bev_hw(manifest, self.root / fmt.MANIFEST)
        self.channels = list(fmt.CHANNELS if channels is None else channels)
        self.stored_channels = fmt.manifest_bev_channels(manifest, self.root / fmt.MANIFEST)
        fmt.require_channels(self.stored_channels, self.channels, self.root / fmt.MANIFEST)
        #: the extra-channel PNG is read only when a channel after road, lane, route is asked for
        self.read_extra = any(self.stored_channels.index(c) >= 3 for c in self.channels)

        self.calib_path = self.rdir / fmt.CALIBRATION
        calib = fmt.read_calibration(self.rdir)
        missing = [c for c in self.cameras if c not in calib]
        if missing:
            raise BevbenchError(
                f"camera(s) {', '.join(missing)} not in this route's rig; available: {', '.join(calib)}",
                path=self.calib_path,
                field="cameras",
            )
        H, W = self.image_size
        self.stored_size = {c: (int(calib[c]["height"]), int(calib[c]["width"])) for c in self.cameras}
        self._interp = {c: resize_interpolation(self.stored_size[c], self.image_size) for c in self.cameras}
        K = [scale_intrinsics(calib[c]["K"], W / calib[c]["width"], H / calib[c]["height"]) for c in self.cameras]
        self.intrinsics = torch.tensor(np.stack(K), dtype=torch.float32)  # [N,3,3] at (H, W)
        self.extrinsics = torch.tensor(np.stack([calib[c]["E"] for c in self.cameras]), dtype=torch.float32)  # [N,4,4]

        index = fmt.read_index(self.rdir)
        frames = index["frame"].to_numpy(dtype=int)
        segments = index["segment"].astype(str).to_numpy()
        sums = fmt.read_checksums(self.rdir) if (self.verify or self.skip_bad) else None
        if self.verify and sums is None:
            log.warning("%s: no %s (written before checksums existed): loader.verify cannot check this route", self.rdir, fmt.CHECKSUMS)
        self._sums = sums if self.verify else None  # checked on every read
        good = self._check_files(frames, sums if self.skip_bad else None)
        self.skipped = int((~good).sum())
        if self.skipped:
            log.warning("%s: skipped %d of %d frames with missing, empty or changed files: %s", self.rdir, self.skipped, len(frames),
                        "; ".join(self.skip_reasons))
        self.frames = frames[good].tolist()
        self.segments = segments[good].tolist()
        self.read_failures = 0  # frames substituted at read time in this process (skip_bad)
        self._bad_reads: set[int] = set()
        self._check_sizes()

    # ------------------------------------------------------------------------------------------- checks
    def _frame_files(self, frame: int) -> list[Path]:
        files = [fmt.image_path(self.rdir, c, frame) for c in self.cameras]
        files += [fmt.bev_path(self.rdir, frame), fmt.trajectory_path(self.rdir, frame)]
        return files + [fmt.bev_extra_path(self.rdir, frame)] if self.read_extra else files

    def _check_files(self, frames: np.ndarray, sums: dict[str, tuple[int, str]] | None = None) -> np.ndarray:
        """bool [F]: every file of the frame exists and is non-empty (one stat per file); with ``sums`` every
        file is read and must match its checksum. ``self.skip_reasons`` names each dropped frame's file."""
        good = np.ones(len(frames), dtype=bool)
        self.skip_reasons: list[str] = []
        for i, frame in enumerate(frames):
            for path in self._frame_files(int(frame)):
                try:
                    if sums is None:
                        ok, problem = os.stat(path).st_size > 0, "empty file"
                    else:
                        raw = path.read_bytes()
                        problem = "empty file" if not raw else _mismatch(raw, sums.get(path.relative_to(self.rdir).as_posix()))
                        ok = problem is None
                except FileNotFoundError:
                    ok, problem = False, "missing file"
                if not ok:
                    if not self.skip_bad:
                        raise BadFileError(f"{problem} (frame {int(frame)}; --skip-bad skips such frames)", path=path)
                    good[i] = False
                    self.skip_reasons.append(f"frame {int(frame)} ({path.relative_to(self.rdir).as_posix()}: {problem})")
                    break
        return good

    def _check_sizes(self) -> None:
        """Decode the first readable frame so that a calibration/raster size mismatch fails at build time."""
        for i in range(len(self.frames)):
            try:
                self._read(i)
                return
            except BadFileError:
                if not self.skip_bad:
                    raise

    # ------------------------------------------------------------------------------------------- reading
    def __len__(self) -> int:
        return len(self.frames)

    def _read(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Decode frame ``i``: (RGB uint8 [N,H,W,3] at the loaded size, bev bool [C,h,w], trajectory bool [h,w])."""
        frame = self.frames[i]
        H, W = self.image_size
        images = np.empty((len(self.cameras), H, W, 3), np.uint8)  # [N,H,W,3]
        sums = self._sums
        for n, cam in enumerate(self.cameras):
            path = fmt.image_path(self.rdir, cam, frame)
            rgb = _decode(path, cv2.IMREAD_COLOR_RGB, sums, f"images/{cam}/{frame:06d}.jpg")  # [h0,w0,3]
            sh, sw = self.stored_size[cam]
            if rgb.shape[:2] != (sh, sw):
                raise BevbenchError(
                    f"camera {cam!r}: calibration says {sw}x{sh} but image {path} is {rgb.shape[1]}x{rgb.shape[0]}",
                    path=self.calib_path,
                    field=f"cameras.{cam}.width/height",
                )
            if (sh, sw) != (H, W):
                interp = self._interp[cam]
                cv2.resize(rgb, (W, H), dst=images[n], interpolation=interp)  # [H,W,3]
            else:
                images[n] = rgb
        h, w = self.bev_hw
        bev_file = fmt.bev_path(self.rdir, frame)
        bev_rgb = _decode(bev_file, cv2.IMREAD_COLOR_RGB, sums, f"bev/{frame:06d}.png")  # [h,w,3] R, G, B = road, lane, route
        traj_file = fmt.trajectory_path(self.rdir, frame)
        traj = _decode(traj_file, cv2.IMREAD_GRAYSCALE, sums, f"trajectory/{frame:06d}.png")  # [h,w]
        rasters = [(bev_file, bev_rgb), (traj_file, traj)]
        packed = None
        if self.read_extra:
            extra_file = fmt.bev_extra_path(self.rdir, frame)
            packed = _decode(extra_file, cv2.IMREAD_UNCHANGED, sums, f"{fmt.BEV_EXTRA}/{frame:06d}.png")  # [h,w] bit-packed
            rasters.append((extra_file, packed))
        for path, arr in rasters:
            if arr.shape[:2] != (h, w):
                raise BevbenchError(f"raster is {arr.shape[1]}x{arr.shape[0]}, dataset.json bev grid is {w}x{h}", path=path)
        base = bev_rgb.transpose(2, 0, 1) > 127  # [3,h,w] road, lane, route
        if self.channels == list(fmt.CHANNELS):
            return images, base, traj > 127
        bev = fmt.select_channels(base.view(np.uint8), packed, self.stored_channels, self.channels) > 0  # [C,h,w]
        return images, bev, traj > 127

    def __getitem__(self, i: int) -> dict[str, Any]:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        if not self.skip_bad:
            return self._sample(i, *self._read(i))
        for k in range(len(self)):
            j = (i + k) % len(self)
            if j in self._bad_reads:
                continue
            try:
                return self._sample(j, *self._read(j))
            except BadFileError as exc:
                self._bad_reads.add(j)
                self.read_failures += 1
                log.warning("skipping bad frame (%d substituted so far in %s): %s", self.read_failures, self.rdir, exc)
        raise BevbenchError("no readable frame left (all were bad)", path=self.rdir)

    def _sample(self, i: int, images: np.ndarray, bev: np.ndarray, traj: np.ndarray) -> dict[str, Any]:
        if self.transform is not None:
            if hasattr(self.transform, "transforms") and hasattr(self.transform, "set_random_seed"):  # an albumentations Compose
                images = np.asarray(self.transform(images=images)["images"])
            else:
                images = self.transform(images)
        sample = {
            "images": torch.from_numpy(np.ascontiguousarray(images)),  # [N,H,W,3] uint8 (finalize_batch permutes)
            "intrinsics": self.intrinsics.clone(),  # [N,3,3]
            "extrinsics": self.extrinsics.clone(),  # [N,4,4]
            "trajectory": torch.from_numpy(traj.view(np.uint8)).unsqueeze(0),  # [1,h,w] uint8 {0,1}
            "bev": torch.from_numpy(np.ascontiguousarray(bev).view(np.uint8)),  # [C,h,w] uint8 {0,1}
            "town": self.town,
            "route": self.route_id,
            "frame": int(self.frames[i]),
            "segment": self.segments[i],
        }
        return sample if self.raw else finalize_batch(sample, self.normalisation)

    def __repr__(self) -> str:
        return f"RouteDataset({self.town}/route_{self.route_id:02d}, {len(self)} frames, cameras={self.cameras}, size={self.image_size})"


def _manifest_bev_hw(manifest: dict[str, Any], path: Path) -> tuple[int, int]:
    try:
        h, w = int(manifest["bev"]["height"]), int(manifest["bev"]["width"])
    except (KeyError, TypeError, ValueError) as exc:
        raise BevbenchError("missing or non-integer bev.height / bev.width", path=path, field="bev") from exc
    if h <= 0 or w <= 0:
        raise BevbenchError(f"non-positive BEV size {h}x{w}", path=path, field="bev")
    return h, w


TENSOR_KEYS = ("images", "intrinsics", "extrinsics", "trajectory", "bev")
META_KEYS = ("town", "route", "frame", "segment")


def _stack(tensors: list[torch.Tensor]) -> torch.Tensor:
    """``torch.stack``; inside a DataLoader worker straight into shared memory (no extra copy when sent)."""
    out = None
    if torch.utils.data.get_worker_info() is not None:
        first = tensors[0]
        storage = first.untyped_storage()._new_shared(len(tensors) * first.numel() * first.element_size(), device="cpu")
        out = first.new(storage).resize_(len(tensors), *first.shape)
    return torch.stack(tensors, 0, out=out)


def collate_batch(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Samples -> batch dict: images [B,N,3,H,W], intrinsics [B,N,3,3], extrinsics [B,N,4,4],
    trajectory [B,1,h,w], bev [B,C,h,w] (stacked, dtype kept); town, route, frame, segment as lists."""
    batch: dict[str, Any] = {k: _stack([s[k] for s in samples]) for k in TENSOR_KEYS}
    for k in META_KEYS:
        batch[k] = [s[k] for s in samples]
    return batch


def _blob_params(height: int, width: int, norm: Normalisation) -> "cv2.dnn.Image2BlobParams":
    p = cv2.dnn.Image2BlobParams()
    p.scalefactor = tuple(1.0 / (255.0 * v) for v in norm[1])
    p.mean = tuple(255.0 * v for v in norm[0])
    p.size = (int(width), int(height))  # the images' own size: no resize
    p.ddepth = cv2.CV_32F
    p.swapRB = False  # already RGB
    return p


def finalize_batch(batch: dict[str, Any], norm: Normalisation = IMAGENET) -> dict[str, Any]:
    """Raw uint8 -> model input, in place; idempotent (float tensors are left alone).

    images uint8 [...,N,H,W,3] (as decoded, one sample or a batch) -> float32 [...,N,3,H,W] (contiguous) normalised
    with ``norm`` = (mean, std) (RGB on [0, 1]: ``(x / 255 - mean) / std``); bev / trajectory uint8 {0,1} -> float32. On the CPU this runs single-threaded
    (OpenCV's ``blobFromImages``, NumPy) so that it never spins up torch's thread pool in the process that
    feeds the model, where idle OpenMP threads would take CPU from the DataLoader workers.
    """
    images = batch["images"]
    if images.dtype == torch.uint8:
        *lead, H, W, C = images.shape
        if images.device.type == "cpu":
            flat = images.numpy().reshape(-1, H, W, C)  # [B*N,H,W,3]
            blob = cv2.dnn.blobFromImagesWithParams(list(flat), _blob_params(H, W, norm))  # [B*N,3,H,W] float32
            batch["images"] = torch.from_numpy(blob).view(*lead, C, H, W)  # [...,N,3,H,W]
        else:
            mean = torch.tensor(norm[0], device=images.device).view(3, 1, 1) * 255.0  # [3,1,1]
            inv_std = 1.0 / (torch.tensor(norm[1], device=images.device).view(3, 1, 1) * 255.0)  # [3,1,1]
            batch["images"] = images.movedim(-1, -3).float().sub_(mean).mul_(inv_std).contiguous()  # [...,N,3,H,W]
    for k in ("bev", "trajectory"):
        t = batch[k]
        if t.dtype != torch.float32:
            batch[k] = torch.from_numpy(t.numpy().astype(np.float32)) if t.device.type == "cpu" else t.float()  # [...,C,h,w]
    return batch
