"""``check-data``: validate a dataset folder (format v1) and name every bad file.

Checks: the manifest; per planned route the calibration (shapes, NaN/inf, rigid E, sizes), the index
(columns, NaN poses, segment labels, unique frames) and its frame count against the manifest's plan; per frame
every file exists, is complete (JPEG ends with FFD9, PNG with its IEND chunk), decodes, and has the size the
calibration / BEV grid says (on a dataset storing more than three BEV channels, the manifest's ``bev_channels``,
each frame's ``bev_extra`` PNG too: grey, at most the bits of the stored extra channels); files no index row refers to, and stray temp files of a killed run. With
``verify`` (default) every file of a route that has ``checksums.csv`` must have the size and CRC32 recorded
there when it was written: this catches bit rot and bad copies that still decode. Routes without checksums
(datasets written before they existed) are counted, not failed; :func:`add_checksums` records them.

One problem per file: the first found (missing, truncated, corrupt, wrong size, then a checksum mismatch).
"""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from bevbench.data import format as fmt
from bevbench.errors import BevbenchError

_PNG_END = b"IEND\xaeB`\x82"


@dataclass(frozen=True)
class Problem:
    """One bad file (or folder) and what is wrong with it."""

    path: str
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}"


def _check_image(path: Path, kind: str, shape: tuple[int, ...], decode: bool, sums: dict | None = None, rel: str = "") -> str | None:
    """None when ``path`` is a complete, decodable image of ``shape`` ([H,W,3] or [H,W]) whose bytes match
    its entry ``rel`` of ``sums`` (a route's checksums; None: not verified); else the problem."""
    if not path.is_file():
        return "missing file"
    data = path.read_bytes()
    if not data:
        return "empty file"
    if kind == "jpg":
        if data[:2] != b"\xff\xd8":
            return "not a JPEG file"
        if data.rstrip(b"\x00")[-2:] != b"\xff\xd9":
            return "truncated JPEG (no end-of-image marker)"
    else:
        if data[:8] != b"\x89PNG\r\n\x1a\n":
            return "not a PNG file"
        if data[-8:] != _PNG_END:
            return "truncated PNG (no IEND chunk)"
    if decode:
        flags = cv2.IMREAD_GRAYSCALE if len(shape) == 2 else cv2.IMREAD_COLOR
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
        if img is None:
            return "corrupt image (does not decode)"
        if img.shape != shape:
            return f"image shape {img.shape}, expected {shape}"
    return _verify(data, sums, rel)


def _verify(data: bytes, sums: dict | None, rel: str) -> str | None:
    """None when ``data`` has the size and CRC32 ``sums[rel]`` records (or ``sums`` is None); else the problem."""
    if sums is None:
        return None
    if rel not in sums:
        return f"no entry in {fmt.CHECKSUMS} (added after the route was written?)"
    size, crc = fmt.checksum_entry(data)
    want_size, want_crc = sums[rel]
    if (size, crc) != (want_size, want_crc):
        return (f"checksum mismatch: {size} bytes with crc32 {crc}, {fmt.CHECKSUMS} recorded {want_size} bytes with crc32 "
                f"{want_crc} (the file changed after it was written: bit rot or a bad copy)")
    return None


def check_dataset(root: str | Path, *, decode: bool = True, verify: bool = True, progress: bool = False) -> tuple[list[Problem], dict[str, int]]:
    """Validate the dataset at ``root``. Returns (problems, counts {routes, frames, files, verified_files,
    routes_with_checksums, routes_without_checksums}).

    ``decode=False`` skips decoding (only existence, completeness markers and the tables are checked).
    ``verify=False`` skips the checksums (``verified_files`` is then 0).
    A missing folder is a :class:`BevbenchError`; everything found inside is reported as a :class:`Problem`.
    """
    root = Path(root)
    if not root.is_dir():
        raise BevbenchError("dataset folder not found", path=root)
    problems: list[Problem] = []
    counts = {"routes": 0, "frames": 0, "files": 0, "verified_files": 0, "routes_with_checksums": 0, "routes_without_checksums": 0}
    planned, bev_shape, extra = _read_plan(root, problems)
    for p in root.glob(".*.tmp"):
        problems.append(Problem(str(p), "stray temp file (interrupted write?)"))

    found = set(fmt.list_routes(root))
    routes = sorted(found | set(planned or {}))
    bar_ctx = _progress(progress)
    with bar_ctx as bar:
        task = bar.add_task("checking", total=len(routes)) if bar else None
        for town, rid in routes:
            rdir = fmt.route_dir(root, town, rid)
            counts["routes"] += 1
            if planned is not None and (town, rid) not in planned:
                problems.append(Problem(str(rdir), "route folder not in the manifest's plan"))
            if not rdir.is_dir():
                problems.append(Problem(str(rdir), "missing route folder (planned in dataset.json)"))
                continue
            problems.extend(_check_route(rdir, planned.get((town, rid)) if planned else None, bev_shape, decode, counts, verify, extra))
            if bar:
                bar.advance(task)
    return problems, counts


def _read_plan(root: Path, problems: list[Problem]) -> tuple[dict[tuple[str, int], int] | None, tuple[int, int] | None, int]:
    """The manifest's planned frames per (town, route), its BEV grid (h, w) and how many BEV channels it stores
    after road, lane, route (in each frame's bev_extra PNG); a bad manifest is a problem."""
    planned: dict[tuple[str, int], int] | None = None
    bev_shape = None
    extra = 0
    try:
        meta = fmt.read_manifest(root)
        extra = len(fmt.manifest_bev_channels(meta, root / fmt.MANIFEST)) - len(fmt.CHANNELS)
        planned = {}
        for split in meta.get("splits", {}).values():
            if isinstance(split, list):  # the recorder's manifest: route keys "Town01:00", frames under "routes"
                if not all(isinstance(k, str) for k in split):  # another writer's form (synthetic): no plan to check
                    planned = None
                    break
                for key in split:
                    town, rid = key.rsplit(":", 1)
                    planned[(town, int(rid))] = int(meta["routes"][key]["frames"])
                continue
            for r in split.get("routes", []):
                planned[(str(r["town"]), int(r["route"]))] = int(r["frames"])
        bev = meta.get("bev", {})
        if "height" in bev and "width" in bev:
            bev_shape = (int(bev["height"]), int(bev["width"]))
    except BevbenchError as exc:
        problems.append(Problem(str(root / fmt.MANIFEST), _msg(exc)))
    except (KeyError, TypeError, ValueError) as exc:
        problems.append(Problem(str(root / fmt.MANIFEST), f"malformed splits/bev section ({exc})"))
    return planned, bev_shape, extra


def add_checksums(root: str | Path, *, progress: bool = False) -> tuple[list[Path], list[Problem]]:
    """Record ``checksums.csv`` for every complete route that has none (a dataset written before checksums
    existed), from its files as they are now. Each such route is checked first (decoded): a route with any
    problem is left without checksums and its problems are returned. Returns (routes given checksums, problems).
    """
    root = Path(root)
    if not root.is_dir():
        raise BevbenchError("dataset folder not found", path=root)
    problems: list[Problem] = []
    planned, bev_shape, extra = _read_plan(root, problems)
    if problems:
        return [], problems
    todo = [fmt.route_dir(root, t, r) for t, r in fmt.list_routes(root)]
    todo = [d for d in todo if (d / fmt.INDEX).is_file() and not (d / fmt.CHECKSUMS).is_file()]
    sealed: list[Path] = []
    with _progress(progress) as bar:
        task = bar.add_task("adding checksums", total=len(todo)) if bar else None
        for rdir in todo:
            key = (rdir.parent.name, int(rdir.name.split("_", 1)[1]))
            found = _check_route(rdir, (planned or {}).get(key), bev_shape, True, defaultdict(int), False, extra)
            problems.extend(found)
            if not found:
                cameras = list(fmt.read_calibration(rdir))
                names = [fmt.CALIBRATION, fmt.INDEX] + [r for f in fmt.read_index(rdir)["frame"] for r in fmt.frame_relpaths(cameras, int(f), bev_extra=extra > 0)]
                fmt.write_checksums(rdir, {n: fmt.file_checksum(rdir / n) for n in names})
                sealed.append(rdir)
            if bar:
                bar.advance(task)
    return sealed, problems


def _check_route(rdir: Path, planned_frames: int | None, bev_shape, decode: bool, counts: dict[str, int], verify: bool = True,
                 extra: int = 0) -> list[Problem]:
    out: list[Problem] = []
    for p in rdir.rglob(".*.tmp"):
        out.append(Problem(str(p), "stray temp file (interrupted write?)"))
    try:
        cal = fmt.read_calibration(rdir)
    except BevbenchError as exc:
        out.append(Problem(str(rdir / fmt.CALIBRATION), _msg(exc)))
        cal = None
    try:
        index = fmt.read_index(rdir)
    except BevbenchError as exc:
        out.append(Problem(str(rdir / fmt.INDEX), _msg(exc)))
        return out
    sums = None
    if verify:
        try:
            sums = fmt.read_checksums(rdir)
        except BevbenchError as exc:
            out.append(Problem(str(rdir / fmt.CHECKSUMS), _msg(exc)))
        else:
            counts["routes_without_checksums" if sums is None else "routes_with_checksums"] += 1
    frames = index["frame"].tolist()
    counts["frames"] += len(frames)
    if planned_frames is not None and len(frames) != planned_frames:
        out.append(Problem(str(rdir / fmt.INDEX), f"{len(frames)} frames, the manifest plans {planned_frames}"))
    if frames != list(range(len(frames))):
        out.append(Problem(str(rdir / fmt.INDEX), "frame numbers are not 0..N-1 in order"))
    if cal is None:
        return out
    expected: set[Path] = {rdir / fmt.CALIBRATION, rdir / fmt.INDEX}
    if sums is not None:  # the tables, when nothing else was wrong with them
        bad = {p.path for p in out}
        for name in (fmt.CALIBRATION, fmt.INDEX):
            err = None if str(rdir / name) in bad else _verify((rdir / name).read_bytes(), sums, name)
            if err:
                out.append(Problem(str(rdir / name), err))
    for f in frames:
        for cam, c in cal.items():
            path = fmt.image_path(rdir, cam, f)
            expected.add(path)
            err = _check_image(path, "jpg", (c["height"], c["width"], 3), decode, sums, path.relative_to(rdir).as_posix())
            if err:
                out.append(Problem(str(path), err))
        rasters = [(fmt.bev_path(rdir, f), (bev_shape + (3,)) if bev_shape else None), (fmt.trajectory_path(rdir, f), bev_shape)]
        if extra:
            rasters.append((fmt.bev_extra_path(rdir, f), bev_shape))
        for path, shape in rasters:
            expected.add(path)
            if shape is None:  # no manifest: take the shape from the first file
                img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
                shape = img.shape if img is not None else (0,)
            err = _check_image(path, "png", tuple(shape), decode, sums, path.relative_to(rdir).as_posix())
            if not err and decode and extra and path.parent.name == fmt.BEV_EXTRA:
                err = _check_bits(path, extra)
            if err:
                out.append(Problem(str(path), err))
    if sums is not None:  # every expected file without a problem matched its checksum
        bad = {p.path for p in out}
        counts["verified_files"] += sum(str(path) not in bad for path in expected)
    if (rdir / fmt.CHECKSUMS).is_file():
        expected.add(rdir / fmt.CHECKSUMS)
    for path in rdir.rglob("*"):
        if path.is_file() and not path.name.startswith(".") and path not in expected:
            out.append(Problem(str(path), "file not referenced by index.csv / calibration.json"))
    counts["files"] += len(expected)
    return out


def _check_bits(path: Path, extra: int) -> str | None:
    """None when the bit-packed PNG sets only bits of the ``extra`` stored channels; else the problem."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint8 or img.ndim != 2:
        return "bev_extra PNG is not a grey 8-bit image"
    stray = int(np.bitwise_or.reduce(img, axis=None)) >> extra
    if stray:
        return f"bits above the {extra} stored extra channel(s) are set (dataset.json bev_channels)"
    return None


def _msg(exc: BevbenchError) -> str:
    text = str(exc)
    if exc.path and text.startswith(exc.path + ": "):
        text = text[len(exc.path) + 2 :]
    return text


class _NoBar:
    def __enter__(self):
        return None

    def __exit__(self, *exc):
        return False


def _progress(enabled: bool):
    if not enabled:
        return _NoBar()
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=Console(stderr=True))
