"""Each corruption of the robustness catalogue changes the input it should, and only that."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bevbench.config import resolve
from bevbench.data.dataset import finalize_batch
from bevbench.data.synthetic import noise_canvas, rig_calibration
from bevbench.errors import BevbenchError
from bevbench.robustness import catalogue as cat
from bevbench.robustness import ops

CAMS = ["left", "front", "right", "rear"]


def _batch(B: int = 3, H: int = 16, W: int = 28) -> dict:
    """A normalised model batch of the real rig's calibration (random images)."""
    cfg = resolve("smoke")
    calib = rig_calibration(cfg.rig)
    K = torch.tensor(np.stack([calib[c]["K"] for c in CAMS]), dtype=torch.float32)
    E = torch.tensor(np.stack([calib[c]["E"] for c in CAMS]), dtype=torch.float32)
    g = torch.Generator().manual_seed(0)
    return {
        "images": torch.randn(B, len(CAMS), 3, H, W, generator=g),
        "intrinsics": K.expand(B, -1, -1, -1).clone(),
        "extrinsics": E.expand(B, -1, -1, -1).clone(),
        "trajectory": torch.zeros(B, 1, 12, 12),
        "bev": torch.zeros(B, 3, 12, 12),
        "town": ["Town02"] * B,
        "route": [0] * B,
        "frame": list(range(B)),
    }


def _unchanged(a: dict, b: dict, *keys: str) -> None:
    for k in keys:
        assert torch.equal(a[k], b[k]), k


def test_black_image_is_what_the_loader_gives_for_black_pixels():
    raw = {"images": torch.zeros(1, 1, 5, 7, 3, dtype=torch.uint8), "bev": torch.zeros(1, 3, 2, 2, dtype=torch.uint8),
           "trajectory": torch.zeros(1, 1, 2, 2, dtype=torch.uint8)}
    loaded = finalize_batch(raw)["images"][0, 0]  # [3,5,7]
    assert torch.allclose(ops.black_image(5, 7), loaded, atol=1e-5)


def test_camera_crash_blacks_only_that_camera():
    b = _batch()
    out = ops.apply_instance(b, CAMS, cat.Instance("camera-crash", 1, ("front",)))
    black = ops.black_image(16, 28)
    assert torch.equal(out["images"][:, 1], black.expand(3, -1, -1, -1))
    for n in (0, 2, 3):
        assert torch.equal(out["images"][:, n], b["images"][:, n])
    _unchanged(out, b, "intrinsics", "extrinsics", "trajectory", "bev")
    assert not torch.equal(b["images"][:, 1], black.expand(3, -1, -1, -1))  # the input batch is not modified


def test_black_image_follows_the_models_normalisation():
    lite = ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5))  # tf_efficientnet_lite*: RGB 0 is -1 after normalising
    raw = {"images": torch.zeros(1, 1, 5, 7, 3, dtype=torch.uint8), "bev": torch.zeros(1, 3, 2, 2, dtype=torch.uint8),
           "trajectory": torch.zeros(1, 1, 2, 2, dtype=torch.uint8)}
    assert torch.allclose(ops.black_image(5, 7, norm=lite), finalize_batch(raw, lite)["images"][0, 0], atol=1e-6)
    assert torch.equal(ops.black_image(5, 7, norm=lite), torch.full((3, 5, 7), -1.0))
    out = ops.apply_instance(_batch(), CAMS, cat.Instance("camera-crash", 1, ("front",)), norm=lite)
    assert torch.equal(out["images"][:, 1], torch.full_like(out["images"][:, 1], -1.0))


def test_blind_reference_is_the_mean_image_of_every_camera_and_nothing_else():
    from bevbench.training.module import blind_batch

    b = _batch()
    for norm in (ops.IMAGENET, ((0.5,) * 3, (0.5,) * 3)):
        out = ops.apply_instance(b, CAMS, cat.BLIND, norm=norm)
        assert torch.equal(out["images"], torch.zeros_like(b["images"]))  # zeros after normalising, whatever the stats
        assert torch.equal(out["images"], blind_batch(b)["images"])  # exactly evaluate's blind pass
        _unchanged(out, b, "intrinsics", "extrinsics", "trajectory", "bev")
    assert not torch.equal(ops.apply_instance(b, CAMS, cat.BLIND)["images"][0, 0], ops.black_image(16, 28))  # not black
    assert cat.BLIND.group == "reference" and cat.BLIND.key == "blind" and "blind" not in cat.CATALOGUE


def test_camera_crash_sets_each_camera_in_turn():
    assert cat.camera_sets(CAMS, 1) == [("left",), ("front",), ("right",), ("rear",)]
    assert cat.camera_sets(CAMS, 2, "rear") == [("left", "rear")]
    assert cat.camera_sets(CAMS[:3], 3) == [("left", "front", "right")]  # k = N: one set
    insts = cat.plan_instances("camera-crash", 2, CAMS)
    assert [i.variant for i in insts] == [("left", "front"), ("front", "right"), ("right", "rear"), ("left", "rear")]
    na = cat.plan_instances("camera-crash", 1, CAMS[:3], start="rear")
    assert len(na) == 1 and not na[0].applicable and "rear" in na[0].reason


def test_frame_lost_probability_nested_and_only_lost_cameras():
    frames = list(range(2000))
    masks = {p: ops.lost_mask(0, p, ["Town02"] * 2000, [0] * 2000, frames, CAMS) for p in (0.2, 0.4, 0.6)}
    for p, m in masks.items():
        assert abs(m.mean() - p) < 0.03
    assert not (masks[0.2] & ~masks[0.4]).any() and not (masks[0.4] & ~masks[0.6]).any()
    assert np.array_equal(masks[0.4], ops.lost_mask(0, 0.4, ["Town02"] * 2000, [0] * 2000, frames, CAMS))  # deterministic
    b = _batch(B=8)
    out = ops.apply_instance(b, CAMS, cat.Instance("frame-lost", 3))
    mask = ops.lost_mask(0, 0.6, b["town"], b["route"], b["frame"], CAMS)
    for i in range(8):
        for n in range(4):
            changed = not torch.equal(out["images"][i, n], b["images"][i, n])
            assert changed == bool(mask[i, n])
    _unchanged(out, b, "intrinsics", "extrinsics")


def test_camera_removed_drops_image_and_calibration_rows():
    b = _batch()
    out = ops.apply_instance(b, CAMS, cat.Instance("camera-removed", 1, ("right",)))
    keep = [0, 1, 3]
    for k in ("images", "intrinsics", "extrinsics"):
        assert out[k].shape[1] == 3
        assert torch.equal(out[k], b[k][:, keep])
    na = cat.plan_instances("camera-removed", 1, CAMS, fixed_cameras="unet takes exactly 4 cameras")
    assert not na[0].applicable and "exactly 4" in na[0].reason
    assert not cat.plan_instances("camera-removed", 3, CAMS[:3])[0].applicable  # would leave no camera


def _rotation_angle(R: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


@pytest.mark.parametrize("severity,deg", [(1, 1.0), (2, 2.0), (3, 5.0)])
def test_extrinsic_yaw_rotates_e_by_the_stated_angle_about_z(severity, deg):
    b = _batch()
    out = ops.apply_instance(b, CAMS, cat.Instance("extrinsic-yaw", severity))
    for n in range(4):
        R0 = b["extrinsics"][0, n, :3, :3].double().numpy()
        R1 = out["extrinsics"][0, n, :3, :3].double().numpy()
        D = R1 @ R0.T  # the error rotation, in the ego frame
        assert _rotation_angle(D) == pytest.approx(deg, abs=1e-3)
        assert abs(D[2, 2] - 1.0) < 1e-6  # about the ego z axis
        assert torch.equal(out["extrinsics"][:, n, :3, 3], b["extrinsics"][:, n, :3, 3])  # centre kept
    _unchanged(out, b, "images", "intrinsics", "trajectory", "bev")


@pytest.mark.parametrize("severity,metres", [(1, 0.05), (2, 0.10), (3, 0.20)])
def test_extrinsic_translation_moves_centres_by_the_stated_distance(severity, metres):
    b = _batch()
    out = ops.apply_instance(b, CAMS, cat.Instance("extrinsic-translation", severity))
    d = (out["extrinsics"][..., :3, 3] - b["extrinsics"][..., :3, 3]).double().norm(dim=-1)  # [B,N]
    assert torch.allclose(d, torch.full_like(d, metres), atol=1e-6)
    assert torch.equal(out["extrinsics"][..., :3, :3], b["extrinsics"][..., :3, :3])
    _unchanged(out, b, "images", "intrinsics")


@pytest.mark.parametrize("severity,deg", [(1, 2.0), (2, 5.0), (3, 10.0)])
def test_intrinsic_fov_changes_the_fov_by_the_stated_angle(severity, deg):
    b = _batch()
    out = ops.apply_instance(b, CAMS, cat.Instance("intrinsic-fov", severity))
    for n in range(4):
        f0, f1 = ops.horizontal_fov(b["intrinsics"][0, n]), ops.horizontal_fov(out["intrinsics"][0, n])
        assert abs(f1 - f0) == pytest.approx(deg, abs=1e-3)
        assert torch.equal(out["intrinsics"][:, n, :2, 2], b["intrinsics"][:, n, :2, 2])  # principal point kept
    _unchanged(out, b, "images", "extrinsics")


IMAGE = [n for n, c in cat.CATALOGUE.items() if c.group == "image"]


@pytest.fixture(scope="module")
def image() -> np.ndarray:
    return noise_canvas(112, 200, np.random.default_rng(3))


@pytest.mark.parametrize("name", IMAGE)
def test_image_corruptions_are_monotone_in_severity(name, image):
    diffs = []
    for s in cat.SEVERITIES:
        out = ops.ImageCorruptor(name, s)(image[None], ["front"], "Town02", 0, 7)[0]
        assert out.shape == image.shape and out.dtype == np.uint8
        diffs.append(float(np.abs(out.astype(np.float64) - image).mean()))
    assert 0 < diffs[0] < diffs[1] < diffs[2], diffs


@pytest.mark.parametrize("name", ["motion-blur", "fog", "snow", "gaussian-noise"])
def test_image_corruptions_are_deterministic_per_frame_and_camera(name, image):
    two = np.stack([image, image[::-1].copy()])
    a = ops.ImageCorruptor(name, 2, seed=5)(two, ["left", "front"], "Town02", 1, 9)
    b = ops.ImageCorruptor(name, 2, seed=5)(two[1:], ["front"], "Town02", 1, 9)  # another camera set, fresh object
    assert np.array_equal(a[1], b[0])  # the same camera of the same frame: the same draw
    c = ops.ImageCorruptor(name, 2, seed=5)(two[1:], ["front"], "Town02", 1, 10)
    assert not np.array_equal(b, c)  # another frame: another draw


def test_selection_rejects_unknown_names_and_severities():
    with pytest.raises(BevbenchError, match="unknown corruption 'haze'"):
        cat.make_selection(["haze"])
    with pytest.raises(BevbenchError, match="severity 4 out of range"):
        cat.make_selection(["fog"], [4])
    with pytest.raises(BevbenchError, match="--scene night=DIR"):
        cat.make_selection(["night"])
    with pytest.raises(BevbenchError, match="unknown scene"):
        cat.make_selection(None, None, None, ["dusk=/tmp"])
    sel = cat.make_selection(["fog", "camera-crash"], [3, 1], None, ["heavy-fog:2=/data/fog"])
    assert sel.corruptions == ["camera-crash", "fog", "heavy-fog"] and sel.severities == [1, 3]
    assert sel.scenes == {("heavy-fog", 2): "/data/fog"}
    assert set(cat.make_selection().corruptions) == set(cat.DEFAULT_CORRUPTIONS)
