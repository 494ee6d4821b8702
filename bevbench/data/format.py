"""Dataset format v1: folder layout, file encodings, atomic writes, validated reads.

Both ``bevbench generate`` (our renderer) and ``bevbench record`` (a real CARLA server) write exactly this;
the loader and ``check-data`` read it. ``docs/dataset.md`` documents it for people.

Layout::

    DIR/dataset.json                      manifest: format, version, source, bev grid, rig, splits, config
    DIR/<town>/route_<id:02d>/
        calibration.json                  per camera: K [3,3] (at the stored image size), E [4,4] camera-to-ego
        checksums.csv                     size and CRC32 of every other file of the route (written before the index)
        index.csv                         one row per frame (INDEX_COLUMNS); written last = the route is complete
        images/<camera>/<frame:06d>.jpg   RGB camera image
        bev/<frame:06d>.png               BEV targets: PNG channels R, G, B = road, lane, route (0 or 255)
        bev_extra/<frame:06d>.png         only with more than 3 stored channels: grey uint8 PNG, bit k = channel 3+k
        trajectory/<frame:06d>.png        sparse-trajectory raster, grey 0 or 255

The manifest's ``bev_channels`` lists the stored channels in order (:func:`bev_channels_meta`; a manifest without
it stores the study's three). In memory: images are RGB uint8 [H,W,3]; BEV targets uint8 {0,1} [C,h,w] (road,
lane, route, then the optional vehicle, pedestrian); the trajectory uint8 {0,1} [h,w].
"""
from __future__ import annotations

import json
import zlib
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd

from bevbench.calibration import camera_calibration  # noqa: F401  (re-exported: part of this module's API)
from bevbench.errors import BevbenchError
from bevbench.io import atomic_write_bytes, atomic_write_json, atomic_write_text  # noqa: F401  (re-exported)

FORMAT_NAME = "bevbench-dataset"
FORMAT_VERSION = 1
MANIFEST = "dataset.json"
CALIBRATION = "calibration.json"
INDEX = "index.csv"
#: Per route: one row per file of the route (frames, calibration.json, index.csv): ``file`` (path relative to the
#: route folder, ``/``-separated), ``bytes`` and ``crc32`` (8 hex digits) of the bytes the writer wrote.
CHECKSUMS = "checksums.csv"
CHECKSUM_COLUMNS = ("file", "bytes", "crc32")
#: The study's three BEV channels, always the first three stored (in the bev PNG's R, G, B).
CHANNELS = ("road", "lane", "route")
#: Manifest key listing the stored BEV channels (absent: CHANNELS).
BEV_CHANNELS_KEY = "bev_channels"
#: Folder of the channels after the first three (bit-packed, at most 8 of them).
BEV_EXTRA = "bev_extra"
MAX_EXTRA_CHANNELS = 8
SEGMENTS = ("straight", "turn", "junction")
#: Per-frame columns of index.csv: frame number, ego pose in the world (CARLA: metres, degrees), distance along
#: the route (metres), segment label (SEGMENTS).
INDEX_COLUMNS = ("frame", "x", "y", "z", "pitch", "yaw", "roll", "s_m", "segment")
#: Optional per-frame columns, written when present (datasets of the driven ego): seconds since the route start,
#: signed lateral offset from the route's lane centre (m, right +), heading error against the route (deg), speed.
DRIVE_COLUMNS = ("t_s", "offset_m", "heading_err_deg", "speed_mps")

cv2.setNumThreads(1)


# ----------------------------------------------------------------------------------------------- paths
def route_dir(root: str | Path, town: str, route_id: int) -> Path:
    """``DIR/<town>/route_<id:02d>``."""
    return Path(root) / town / f"route_{int(route_id):02d}"


def image_path(rdir: str | Path, camera: str, frame: int) -> Path:
    return Path(rdir) / "images" / camera / f"{int(frame):06d}.jpg"


def bev_path(rdir: str | Path, frame: int) -> Path:
    return Path(rdir) / "bev" / f"{int(frame):06d}.png"


def bev_extra_path(rdir: str | Path, frame: int) -> Path:
    """``bev_extra/<frame:06d>.png``: the channels after road, lane, route (bit-packed)."""
    return Path(rdir) / BEV_EXTRA / f"{int(frame):06d}.png"


def trajectory_path(rdir: str | Path, frame: int) -> Path:
    return Path(rdir) / "trajectory" / f"{int(frame):06d}.png"


# ----------------------------------------------------------------------------------------------- atomic writes
# atomic_write_bytes / atomic_write_text / atomic_write_json live in bevbench.io (below the towns and render
# layers, which use them too) and are re-exported here (imported at the top of this module)


# ----------------------------------------------------------------------------------------------- encodings
def encode_image(rgb: np.ndarray, quality: int = 90) -> bytes:
    """RGB uint8 [H,W,3] -> JPEG bytes (deterministic for the same input and quality)."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def encode_bev(bev: np.ndarray) -> bytes:
    """BEV targets [3,h,w] (bool or {0,1}) -> PNG bytes with R, G, B = road, lane, route."""
    bev = np.asarray(bev)
    if bev.ndim != 3 or bev.shape[0] != 3:
        raise ValueError(f"bev must be [3,h,w], got {bev.shape}")
    rgb = np.moveaxis((bev > 0).astype(np.uint8) * 255, 0, -1)  # [h,w,3]
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def encode_bev_extra(extra: np.ndarray) -> bytes:
    """Channels 4.. of the BEV targets [K,h,w] (bool or {0,1}, 1 <= K <= 8) -> one grey uint8 PNG whose bit k is
    channel k (lossless)."""
    extra = np.asarray(extra)
    if extra.ndim != 3 or not 1 <= extra.shape[0] <= MAX_EXTRA_CHANNELS:
        raise ValueError(f"extra bev channels must be [K,h,w] with 1 <= K <= {MAX_EXTRA_CHANNELS}, got {extra.shape}")
    bits = (extra > 0).astype(np.uint8) << np.arange(extra.shape[0], dtype=np.uint8)[:, None, None]  # [K,h,w]
    packed = np.bitwise_or.reduce(bits, axis=0)  # [h,w] uint8
    ok, buf = cv2.imencode(".png", packed, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def decode_bev_extra(packed: np.ndarray, k: int) -> np.ndarray:
    """Bit-packed grey [h,w] uint8 -> channel ``k`` (0 = the first channel after route) as uint8 {0,1} [h,w]."""
    return (np.asarray(packed, np.uint8) >> np.uint8(k)) & np.uint8(1)


def encode_trajectory(traj: np.ndarray) -> bytes:
    """Trajectory raster [h,w] (bool or {0,1}) -> grey PNG bytes."""
    ok, buf = cv2.imencode(".png", (np.asarray(traj) > 0).astype(np.uint8) * 255, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def write_frame(
    rdir: str | Path,
    frame: int,
    images: dict[str, np.ndarray],
    bev: np.ndarray,
    trajectory: np.ndarray,
    jpeg_quality: int = 90,
    checksums: dict[str, tuple[int, str]] | None = None,
) -> int:
    """Write one frame's files atomically. Returns the bytes written. ``checksums`` (a dict) receives
    ``{path relative to rdir: (bytes, crc32)}`` of each file, computed from the bytes written.

    ``bev`` is [C,h,w] with C >= 3 in the dataset's ``bev_channels`` order: the first three go to the bev PNG (as
    ever), channels 4.. to ``bev_extra/<frame>.png`` (bit-packed; :func:`encode_bev_extra`)."""
    total = 0
    bev = np.asarray(bev)
    if bev.ndim != 3 or bev.shape[0] < 3:
        raise ValueError(f"bev must be [C,h,w] with C >= 3, got {bev.shape}")
    files = [(image_path(rdir, cam, frame), encode_image(rgb, jpeg_quality)) for cam, rgb in images.items()]
    files += [(bev_path(rdir, frame), encode_bev(bev[:3])), (trajectory_path(rdir, frame), encode_trajectory(trajectory))]
    if bev.shape[0] > 3:
        files.append((bev_extra_path(rdir, frame), encode_bev_extra(bev[3:])))
    for path, data in files:
        atomic_write_bytes(path, data)
        total += len(data)
        if checksums is not None:
            checksums[path.relative_to(rdir).as_posix()] = checksum_entry(data)
    return total


# ----------------------------------------------------------------------------------------------- checksums
def crc32_hex(data: bytes) -> str:
    """CRC32 of ``data`` as 8 lower-case hex digits (zlib; about 7 GB/s, so verifying costs little beside decoding)."""
    return f"{zlib.crc32(data) & 0xFFFFFFFF:08x}"


def checksum_entry(data: bytes) -> tuple[int, str]:
    """``(bytes, crc32)`` of a file's content."""
    return len(data), crc32_hex(data)


def file_checksum(path: str | Path) -> tuple[int, str]:
    """``(bytes, crc32)`` of a file on disk (for frames a killed run wrote and a resume keeps)."""
    return checksum_entry(Path(path).read_bytes())


def frame_relpaths(cameras, frame: int, bev_extra: bool = False) -> list[str]:
    """A frame's files relative to its route folder (images per camera, bev, trajectory, and with ``bev_extra``,
    i.e. a dataset storing more than 3 BEV channels, the extra-channel PNG)."""
    out = [image_path("", c, frame).as_posix() for c in cameras] + [bev_path("", frame).as_posix(), trajectory_path("", frame).as_posix()]
    return out + [bev_extra_path("", frame).as_posix()] if bev_extra else out


def read_checksums(rdir: str | Path) -> dict[str, tuple[int, str]] | None:
    """``{relative path: (bytes, crc32)}`` from the route's ``checksums.csv``; None when the route has none
    (written before checksums existed). A malformed file is a :class:`BevbenchError` naming it."""
    path = Path(rdir) / CHECKSUMS
    if not path.is_file():
        return None
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    if not lines or tuple(lines[0].split(",")) != CHECKSUM_COLUMNS:
        raise BevbenchError(f"header is not {','.join(CHECKSUM_COLUMNS)}", path=path, field="header")
    out: dict[str, tuple[int, str]] = {}
    for n, line in enumerate(lines[1:], start=2):
        parts = line.rsplit(",", 2)
        try:
            name, size, crc = parts[0], int(parts[1]), parts[2]
            int(crc, 16)
        except (IndexError, ValueError):
            raise BevbenchError(f"malformed row {n}: {line[:80]!r}", path=path, field="crc32") from None
        out[name] = (size, crc.lower())
    return out


def write_checksums(rdir: str | Path, checksums: dict[str, tuple[int, str]]) -> None:
    """Write ``checksums.csv`` (rows sorted by file, so the same files give the same bytes)."""
    rows = [",".join(CHECKSUM_COLUMNS)] + [f"{name},{size},{crc}" for name, (size, crc) in sorted(checksums.items())]
    atomic_write_text(Path(rdir) / CHECKSUMS, "\n".join(rows) + "\n")


# ----------------------------------------------------------------------------------------------- reads
def _imread(path: Path, flags: int) -> np.ndarray:
    if not path.is_file():
        raise BevbenchError("missing file", path=path)
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, flags) if data.size else None
    if img is None:
        raise BevbenchError("corrupt or unreadable image", path=path)
    return img


def read_image(path: str | Path) -> np.ndarray:
    """JPEG/PNG -> RGB uint8 [H,W,3]; a missing or corrupt file is a :class:`BevbenchError` naming it."""
    return cv2.cvtColor(_imread(Path(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def read_bev(path: str | Path, channels=None, stored=None) -> np.ndarray:
    """BEV PNG ``DIR/<town>/route_XX/bev/<frame>.png`` -> uint8 {0,1} [C,h,w] of ``channels`` (default: road,
    lane, route), in that order. Channels after the first three come from the frame's ``bev_extra`` PNG;
    ``stored`` is the dataset's stored channel list (default: read from its ``dataset.json``, three folders up).
    A channel the dataset does not store is a one-line :class:`BevbenchError` naming dataset.json."""
    path = Path(path)
    channels = list(CHANNELS if channels is None else channels)
    rgb = cv2.cvtColor(_imread(path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    base = np.moveaxis(rgb > 127, -1, 0).astype(np.uint8)  # [3,h,w]
    if channels == list(CHANNELS):
        return np.ascontiguousarray(base)
    if stored is None:
        root = path.parent.parent.parent.parent
        stored = manifest_bev_channels(read_manifest(root), root / MANIFEST)
    require_channels(stored, channels, path.parent.parent.parent.parent / MANIFEST)
    packed = _imread(path.parent.parent / BEV_EXTRA / path.name, cv2.IMREAD_UNCHANGED) if len(stored) > 3 else None
    return np.ascontiguousarray(select_channels(base, packed, stored, channels))


def select_channels(base: np.ndarray, packed: np.ndarray | None, stored, channels) -> np.ndarray:
    """The ``channels`` (names) of a frame as uint8 {0,1} [C,h,w]: ``base`` is road, lane, route {0,1} [3,h,w],
    ``packed`` the bit-packed extra PNG [h,w] (None when ``stored`` has only three channels)."""
    stored = list(stored)
    out = []
    for name in channels:
        i = stored.index(name)
        out.append(base[i] if i < 3 else decode_bev_extra(packed, i - 3))  # [h,w]
    return np.stack(out).astype(np.uint8, copy=False)  # [C,h,w]


def bev_channels_meta(channels) -> dict[str, list[str]]:
    """The manifest entry recording the stored BEV channels (merge it into ``write_manifest``'s meta):
    ``{"bev_channels": [...]}``; the list is validated like ``bev.channels``."""
    from bevbench.config import validate_channels

    return {BEV_CHANNELS_KEY: validate_channels(list(channels), field=BEV_CHANNELS_KEY)}


def manifest_bev_channels(meta: dict[str, Any], path: str | Path = MANIFEST) -> list[str]:
    """The stored BEV channels of a manifest: its ``bev_channels``, else its ``bev.channels``, else the study's
    three (datasets written before the optional channels existed). A malformed list is a BevbenchError."""
    from bevbench.config import validate_channels

    bev = meta.get("bev") if isinstance(meta.get("bev"), dict) else {}
    if BEV_CHANNELS_KEY in meta:
        value, field = meta[BEV_CHANNELS_KEY], BEV_CHANNELS_KEY
    elif "channels" in bev:
        value, field = bev["channels"], "bev.channels"
    else:
        return list(CHANNELS)
    try:
        return validate_channels(value, field=field)
    except BevbenchError as exc:
        raise BevbenchError(str(exc), path=path) from None


def require_channels(stored, wanted, path: str | Path = MANIFEST) -> None:
    """Every channel of ``wanted`` must be in ``stored`` (the dataset's ``bev_channels``); else a one-line
    :class:`BevbenchError` naming the manifest, the missing channels and what the dataset has."""
    missing = [c for c in wanted if c not in stored]
    if missing:
        raise BevbenchError(
            f"the dataset does not store BEV channel(s) {', '.join(missing)} (its {BEV_CHANNELS_KEY} is {', '.join(stored)}); "
            "generate it with them (e.g. --set generate.variant=traffic) or drop them from bev.channels",
            path=path, field=BEV_CHANNELS_KEY)


def read_trajectory(path: str | Path) -> np.ndarray:
    """Trajectory PNG -> uint8 {0,1} [h,w]."""
    return (_imread(Path(path), cv2.IMREAD_GRAYSCALE) > 127).astype(np.uint8)


# ----------------------------------------------------------------------------------------------- calibration
# camera_calibration (one camera's entry) lives in bevbench.calibration, re-exported here


def write_calibration(rdir: str | Path, cameras: dict[str, dict[str, Any]]) -> None:
    """Write ``calibration.json`` (entries from :func:`camera_calibration`, in rig order)."""
    # JSON keys are written sorted; ``camera_order`` keeps the rig order
    atomic_write_json(Path(rdir) / CALIBRATION, {"version": FORMAT_VERSION, "cameras": cameras, "camera_order": list(cameras)})


def read_calibration(rdir: str | Path) -> dict[str, dict[str, Any]]:
    """Read and validate ``calibration.json``: name -> {"K": [3,3] array, "E": [4,4] array, width, height},
    in rig order when the file has ``camera_order``.

    Wrong shapes, NaN/inf entries, a non-positive focal length or a non-rigid E are errors naming the field.
    """
    path = Path(rdir) / CALIBRATION
    if not path.is_file():
        raise BevbenchError("missing calibration file", path=path)
    try:
        data = json.loads(path.read_text())
        cameras = data["cameras"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise BevbenchError(f"malformed calibration JSON ({exc})", path=path) from exc
    order = data.get("camera_order") if isinstance(data, dict) else None
    if isinstance(order, list) and sorted(order) == sorted(cameras):
        cameras = {name: cameras[name] for name in order}
    out = {}
    for name, cam in cameras.items():
        entry = dict(cam)
        for key, shape in (("K", (3, 3)), ("E", (4, 4))):
            try:
                arr = np.asarray(cam[key], dtype=np.float64)
            except (KeyError, ValueError, TypeError) as exc:
                raise BevbenchError("missing or non-numeric matrix", path=path, field=f"cameras.{name}.{key}") from exc
            if arr.shape != shape:
                raise BevbenchError(f"shape {arr.shape}, expected {shape}", path=path, field=f"cameras.{name}.{key}")
            if not np.all(np.isfinite(arr)):
                raise BevbenchError("contains NaN or inf", path=path, field=f"cameras.{name}.{key}")
            entry[key] = arr
        K, E = entry["K"], entry["E"]
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise BevbenchError("non-positive focal length", path=path, field=f"cameras.{name}.K")
        if not np.allclose(E[:3, :3] @ E[:3, :3].T, np.eye(3), atol=1e-4) or not np.allclose(E[3], [0, 0, 0, 1]):
            raise BevbenchError("not a rigid transform", path=path, field=f"cameras.{name}.E")
        for key in ("width", "height"):
            if not isinstance(cam.get(key), int) or cam[key] <= 0:
                raise BevbenchError("missing or non-positive image size", path=path, field=f"cameras.{name}.{key}")
        out[name] = entry
    if not out:
        raise BevbenchError("no cameras", path=path, field="cameras")
    return out


# ----------------------------------------------------------------------------------------------- index
def write_index(rdir: str | Path, index: pd.DataFrame, checksums: dict[str, tuple[int, str]] | None = None) -> None:
    """Write ``index.csv`` (columns INDEX_COLUMNS). Written last: its presence marks the route complete.

    ``checksums`` (the frames' ``{relative path: (bytes, crc32)}``, e.g. from :func:`write_frame`): first
    ``checksums.csv`` is written with those plus ``calibration.json`` and the index itself, then the index.
    """
    missing = [c for c in INDEX_COLUMNS if c not in index.columns]
    if missing:
        raise ValueError(f"index lacks columns {missing}")
    cols = list(INDEX_COLUMNS) + [c for c in DRIVE_COLUMNS if c in index.columns]
    text = index.loc[:, cols].to_csv(index=False, float_format="%.6f")
    if checksums is not None:
        sums = dict(checksums)
        sums[CALIBRATION] = file_checksum(Path(rdir) / CALIBRATION)
        sums[INDEX] = checksum_entry(text.encode("utf-8"))
        write_checksums(rdir, sums)
    atomic_write_text(Path(rdir) / INDEX, text)


def read_index(rdir: str | Path) -> pd.DataFrame:
    """Read and validate ``index.csv``: required columns, no NaN pose, known segment labels, unique frames."""
    path = Path(rdir) / INDEX
    if not path.is_file():
        raise BevbenchError("missing index file (route not complete?)", path=path)
    try:
        df = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise BevbenchError(f"malformed CSV ({exc})", path=path) from exc
    for col in INDEX_COLUMNS:
        if col not in df.columns:
            raise BevbenchError("missing column", path=path, field=col)
    for col in ("x", "y", "z", "pitch", "yaw", "roll", "s_m"):
        values = pd.to_numeric(df[col], errors="coerce")
        bad = ~np.isfinite(values.to_numpy(dtype=float))
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise BevbenchError(f"NaN or non-numeric value in row {row} (frame {df['frame'].iloc[row]})", path=path, field=col)
        df[col] = values.astype(float)
    unknown = set(df["segment"].astype(str)) - set(SEGMENTS)
    if unknown:
        raise BevbenchError(f"unknown segment labels {sorted(unknown)}; valid: {', '.join(SEGMENTS)}", path=path, field="segment")
    if df["frame"].duplicated().any():
        raise BevbenchError("duplicate frame numbers", path=path, field="frame")
    df["frame"] = df["frame"].astype(int)
    return df


# ----------------------------------------------------------------------------------------------- manifest
def write_manifest(root: str | Path, meta: dict[str, Any]) -> None:
    """Write ``dataset.json`` with format name and version added."""
    atomic_write_json(Path(root) / MANIFEST, {"format": FORMAT_NAME, "version": FORMAT_VERSION, **meta})


def read_manifest(root: str | Path) -> dict[str, Any]:
    """Read ``dataset.json``; a missing file, another format or a newer version is an error."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        raise BevbenchError("not a bevbench dataset (no dataset.json)", path=path)
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BevbenchError(f"malformed JSON ({exc})", path=path) from exc
    if meta.get("format") != FORMAT_NAME:
        raise BevbenchError(f"format is {meta.get('format')!r}, expected {FORMAT_NAME!r}", path=path, field="format")
    if meta.get("version") != FORMAT_VERSION:
        raise BevbenchError(f"version {meta.get('version')!r} not supported (this bevbench reads {FORMAT_VERSION})", path=path, field="version")
    return meta


def dataset_digest(root: str | Path) -> str:
    """16 hex digits of SHA-256 over ``dataset.json`` and, per route in order, its ``checksums.csv`` (which pins
    every file's bytes) or, on a route without checksums, its ``calibration.json`` and ``index.csv``. The same
    data gives the same digest on any machine; it reads only these small tables."""
    import hashlib

    root = Path(root)
    h = hashlib.sha256((root / MANIFEST).read_bytes())
    for town, rid in list_routes(root):
        rdir = route_dir(root, town, rid)
        names = [CHECKSUMS] if (rdir / CHECKSUMS).is_file() else [CALIBRATION, INDEX]
        for name in names:
            path = rdir / name
            h.update(f"\n{town}/{rdir.name}/{name}\n".encode())
            h.update(path.read_bytes() if path.is_file() else b"(missing)")
    return h.hexdigest()[:16]


def manifest_split_frames(meta: dict[str, Any]) -> dict[str, int]:
    """Frames per split of a manifest: the generator's plan (``splits.<s>.frames``) or the recorder's
    (``splits.<s>`` = route keys, frames from ``routes``)."""
    out: dict[str, int] = {}
    routes = meta.get("routes") if isinstance(meta.get("routes"), dict) else {}
    for split, value in (meta.get("splits") or {}).items():
        if isinstance(value, dict) and isinstance(value.get("frames"), int):
            out[split] = value["frames"]
        elif isinstance(value, list) and all(isinstance(k, str) for k in value):
            out[split] = sum(int((routes.get(k) or {}).get("frames", 0)) for k in value)
    return out


def list_routes(root: str | Path) -> list[tuple[str, int]]:
    """All (town, route id) folders under a dataset root, sorted."""
    out = []
    for town_dir in sorted(p for p in Path(root).iterdir() if p.is_dir()):
        for rdir in sorted(town_dir.glob("route_*")):
            try:
                out.append((town_dir.name, int(rdir.name.split("_", 1)[1])))
            except ValueError:
                continue
    return out
