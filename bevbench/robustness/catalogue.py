"""The catalogue of test-time corruptions: names, groups, the parameter of each of the three severities.

Four groups (RoboBEV's eight corruptions, plus camera removal, calibration errors, JPEG, noise and rendered
scene shifts)::

    sensor       camera-crash, frame-lost, camera-removed
    calibration  extrinsic-yaw, extrinsic-translation, intrinsic-fov
    image        motion-blur, color-quant, bright, dark, fog, snow, jpeg, gaussian-noise
    scene        night, heavy-fog, rain        (re-rendered datasets, not filters: ``--scene NAME=DIR``)

Each corruption has exactly three severities (1 = mild, 3 = severe) with one documented parameter each
(:attr:`Corruption.levels`); the functions that apply them are in :mod:`bevbench.robustness.ops`. A
scene shift has one rendered level per dataset given (default severity 1, ``--scene NAME:S=DIR`` for more).

:func:`plan_instances` expands a corruption and severity into the concrete evaluations ("instances") for
one model's cameras: ``camera-crash`` and ``camera-removed`` at severity k act on k consecutive cameras of
the model's own camera order, starting at the named camera or, by default, at each camera in turn (the
reported IoU is the mean over those variants).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

from bevbench.errors import BevbenchError, unknown_name
from bevbench.report.robustness import GROUPS  # noqa: F401  (the groups' order, shared with the report's tables)
BLIND_NAME = "blind"  # the blind reference (:data:`BLIND`)
#: The evaluations without severities and outside the mRR: the clean images and the blind reference.
UNGRADED = ("clean", BLIND_NAME)


def split_key(corruption: str, severity: int) -> str:
    """Name of an aggregated result: ``{corruption}-{severity}``, or the bare name for :data:`UNGRADED` ones."""
    return corruption if corruption in UNGRADED else f"{corruption}-{int(severity)}"
SEVERITIES = (1, 2, 3)


@dataclass(frozen=True)
class Corruption:
    """One corruption: ``levels[s - 1]`` is its parameter at severity ``s`` (in ``unit``)."""

    name: str
    group: str
    levels: tuple[float, ...]
    unit: str
    doc: str
    library: str = ""  # the albumentations transform of an image corruption

    def level(self, severity: int) -> float:
        return self.levels[int(severity) - 1]


def _c(*args, **kw) -> Corruption:
    return Corruption(*args, **kw)


CATALOGUE: dict[str, Corruption] = {
    c.name: c
    for c in (
        # ------------------------------------------------------------------------------- sensor failures
        _c("camera-crash", "sensor", (1, 2, 3), "cameras",
           "k cameras black for the whole split (k consecutive cameras of the model's order)"),
        _c("frame-lost", "sensor", (0.2, 0.4, 0.6), "probability",
           "each camera black with probability p in each frame (independently; nested across severities)"),
        _c("camera-removed", "sensor", (1, 2, 3), "cameras",
           "k cameras absent from the batch (images, K and E): the model runs with N - k cameras"),
        # ------------------------------------------------------------------------------- calibration
        _c("extrinsic-yaw", "calibration", (1.0, 2.0, 5.0), "degrees",
           "E given to the model rotated about the ego z axis through the camera centre, sign per camera"),
        _c("extrinsic-translation", "calibration", (0.05, 0.10, 0.20), "metres",
           "camera position in E moved by this distance, in a fixed random 3D direction per camera"),
        _c("intrinsic-fov", "calibration", (2.0, 5.0, 10.0), "degrees",
           "K given to the model is that of a horizontal FOV this much wider or narrower (sign per camera)"),
        # ------------------------------------------------------------------------------- image (albumentations)
        _c("motion-blur", "image", (7, 13, 21), "kernel px at 256 px width",
           "linear motion blur in a random direction, kernel scaled to the loaded width", "MotionBlur"),
        _c("color-quant", "image", (5, 4, 3), "bits per channel", "colour quantisation", "Posterize"),
        _c("bright", "image", (0.2, 0.35, 0.5), "added brightness (fraction of 255)",
           "over-exposure: a constant added to every pixel", "RandomBrightnessContrast"),
        _c("dark", "image", (0.5, 0.3, 0.15), "exposure gain",
           "under-exposure: every pixel multiplied by the gain", "MultiplicativeNoise"),
        _c("fog", "image", (0.3, 0.5, 0.7), "fog coefficient", "synthetic fog patches", "RandomFog"),
        _c("snow", "image", (0.2, 0.35, 0.5), "snow point", "snow texture: flakes, brighter and bluer image", "RandomSnow"),
        _c("jpeg", "image", (20, 10, 5), "JPEG quality", "JPEG re-compression", "ImageCompression"),
        _c("gaussian-noise", "image", (0.04, 0.08, 0.16), "noise std (fraction of 255)",
           "per-pixel, per-channel Gaussian sensor noise", "GaussNoise"),
        # ------------------------------------------------------------------------------- scene shifts (rendered)
        _c("night", "scene", (1, 2, 3), "rendered level", "the town re-rendered at night"),
        _c("heavy-fog", "scene", (1, 2, 3), "rendered level", "the town re-rendered in heavy fog"),
        _c("rain", "scene", (1, 2, 3), "rendered level", "the town re-rendered in rain"),
    )
}

#: Corruptions evaluated by default (scene shifts need their rendered datasets, ``--scene``).
DEFAULT_CORRUPTIONS = tuple(n for n, c in CATALOGUE.items() if c.group != "scene")
SCENES = tuple(n for n, c in CATALOGUE.items() if c.group == "scene")
#: Corruptions evaluated on the clean images (per-model batch changes, no image filter).
BATCH_KINDS = ("camera-crash", "frame-lost", "camera-removed", "extrinsic-yaw", "extrinsic-translation", "intrinsic-fov")


def get(name: str) -> Corruption:
    """The corruption called ``name``; an unknown name is a :class:`BevbenchError` listing the valid ones."""
    if name not in CATALOGUE:
        raise unknown_name("corruption", name, list(CATALOGUE))
    return CATALOGUE[name]


def check_severities(severities: Sequence[int], field: str = "--severities") -> list[int]:
    """Sorted unique severities, each in 1..3 (else a one-line error naming ``field``)."""
    out = []
    for s in severities:
        try:
            v = int(s)
        except (TypeError, ValueError):
            raise BevbenchError(f"severity {s!r} is not an integer (valid: 1, 2, 3)", field=field) from None
        if v not in SEVERITIES:
            raise BevbenchError(f"severity {v} out of range (valid: 1, 2, 3)", field=field)
        out.append(v)
    if not out:
        raise BevbenchError("no severity given (valid: 1, 2, 3)", field=field)
    return sorted(set(out))


@dataclass(frozen=True)
class Instance:
    """One evaluation of one model: a corruption at a severity, on a camera ``variant`` (crash / removed),
    or ``applicable=False`` with the ``reason``."""

    corruption: str
    severity: int
    variant: tuple[str, ...] = ()
    applicable: bool = True
    reason: str = ""

    @property
    def group(self) -> str:
        if self.corruption in UNGRADED:
            return "clean" if self.corruption == "clean" else "reference"
        return CATALOGUE[self.corruption].group

    @property
    def key(self) -> str:
        """Split name of the aggregated result: ``{corruption}-{severity}`` (``clean`` for the clean images)."""
        return split_key(self.corruption, self.severity)

    @property
    def variant_name(self) -> str:
        return "+".join(self.variant) if self.variant else "all"


CLEAN = Instance("clean", 0)
#: The blind reference, evaluated for every model in every run (not a corruption: no severities, left out of the
#: mRR and the worst corruption): every camera image the mean image of the model's normalisation (zeros after
#: normalising, as ``evaluate``'s blind pass), so the model sees only the route raster (and K, E).
#: Its IoU is what a model scores without looking at the cameras; a clean score close to it means the model
#: hardly uses them, and its resilience rates then say little about robustness.
BLIND = Instance(BLIND_NAME, 0)


def camera_sets(cameras: Sequence[str], k: int, start: str | None = None) -> list[tuple[str, ...]]:
    """Sets of ``k`` consecutive cameras of ``cameras`` (cyclic), starting at ``start`` or at each camera in
    turn; duplicates removed (k = N gives one set). Each set keeps the model's camera order."""
    cams = list(cameras)
    n = len(cams)
    if k > n or k <= 0:
        return []
    starts = [cams.index(start)] if start is not None else range(n)
    out: list[tuple[str, ...]] = []
    for i in starts:
        picked = {cams[(i + j) % n] for j in range(k)}
        s = tuple(c for c in cams if c in picked)
        if s not in out:
            out.append(s)
    return out


def plan_instances(name: str, severity: int, cameras: Sequence[str], start: str | None = None,
                   fixed_cameras: str = "") -> list[Instance]:
    """The instances of one corruption and severity for a model loading ``cameras``.

    ``start``: first camera of the crash / removed sets (None: each camera in turn). ``fixed_cameras``: why
    the model cannot run with fewer cameras ("" when it can); a removed camera is then not applicable.
    """
    c = get(name)
    if name in ("camera-crash", "camera-removed"):
        k = int(c.level(severity))
        if start is not None and start not in cameras:
            return [Instance(name, severity, (), False, f"the model does not load camera {start!r}")]
        if name == "camera-removed":
            if fixed_cameras:
                return [Instance(name, severity, (), False, fixed_cameras)]
            if k >= len(cameras):
                return [Instance(name, severity, (), False, f"removing {k} of {len(cameras)} cameras leaves none")]
        sets = camera_sets(cameras, k, start)
        if not sets:
            return [Instance(name, severity, (), False, f"the model has only {len(cameras)} cameras")]
        return [Instance(name, severity, s) for s in sets]
    return [Instance(name, severity)]


@dataclass
class Selection:
    """What to evaluate: corruption names (catalogue order), severities, the crash/removed start camera, and
    the rendered scene datasets ``{(scene, severity): dataset folder}``."""

    corruptions: list[str] = field(default_factory=lambda: list(DEFAULT_CORRUPTIONS))
    severities: list[int] = field(default_factory=lambda: list(SEVERITIES))
    camera: str | None = None
    scenes: dict[tuple[str, int], str] = field(default_factory=dict)


def parse_scene(text: str) -> tuple[str, int, str]:
    """``"night=DIR"`` or ``"heavy-fog:2=DIR"`` -> (scene, severity, DIR); bad input names ``--scene``."""
    head, sep, path = text.partition("=")
    if not sep or not path.strip():
        raise BevbenchError(f"expected NAME[:SEVERITY]=DIR, got {text!r}", field="--scene")
    name, _, sev = head.strip().partition(":")
    if name not in SCENES:
        raise unknown_name("scene", name, list(SCENES))
    severity = check_severities([sev or 1], field="--scene")[0]
    return name, severity, path.strip()


def make_selection(corruptions: Sequence[str] | None = None, severities: Sequence[int] | None = None,
                   camera: str | None = None, scenes: Sequence[str] | None = None) -> Selection:
    """Validate the command's choices into a :class:`Selection` (unknown names and severities are errors).

    Without ``corruptions``: every image, sensor and calibration corruption, plus the scenes given. A scene
    named in ``corruptions`` needs its dataset in ``scenes``.
    """
    scene_map: dict[tuple[str, int], str] = {}
    for text in scenes or []:
        name, sev, path = parse_scene(text)
        scene_map[(name, sev)] = path
    if corruptions:
        names = [get(n).name for n in corruptions]
        for n in names:
            if CATALOGUE[n].group == "scene" and not any(s == n for s, _ in scene_map):
                raise BevbenchError(f"scene shift {n!r} is a re-rendered dataset: give it with --scene {n}=DIR "
                                    "(docs/robustness.md)", field="--corruptions")
        names += [s for s, _ in scene_map if s not in names]
    else:
        names = list(DEFAULT_CORRUPTIONS) + [s for s, _ in scene_map]
    order = list(CATALOGUE)
    names = sorted(set(names), key=order.index)
    sevs = check_severities(severities if severities is not None else SEVERITIES)
    return Selection(names, sevs, camera or None, scene_map)
