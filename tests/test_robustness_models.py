"""The robustness runner's model-side pieces: the CVT runs with a camera removed, the UNet is reported not
applicable; calibration errors cannot reach the UNet; the feature cache changes nothing but the cost; image
corruptions are applied in the loader's dataset and change only the images."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from bevbench.config import resolve
from bevbench.data.datamodule import BevDataModule
from bevbench.data.synthetic import write_synthetic_dataset
from bevbench.robustness import catalogue as cat
from bevbench.robustness.cache import attach
from bevbench.robustness.ops import apply_instance
from bevbench.robustness.loader import PassDataset, frame_subset
from bevbench.robustness.runner import LoadedModel, Pass, plan, probe
from bevbench.training.module import BevModule

CAMS = ["left", "front", "right", "rear"]


def _model(name: str, **overrides) -> LoadedModel:
    torch.manual_seed(0)
    cfg = resolve("smoke", {"model.name": name, "loader.cameras": 4, **overrides})
    module = BevModule(cfg.to_dict()).eval()
    return LoadedModel(f"{name}-l1-4cam", "run", module, list(CAMS), 0.5, index=[0, 1, 2, 3])


@pytest.fixture(scope="module")
def batch() -> dict:
    cfg = resolve("smoke")
    from bevbench.data.synthetic import rig_calibration

    calib = rig_calibration(cfg.rig)
    B, H, W = 2, cfg.loader.image_height, cfg.loader.image_width
    g = torch.Generator().manual_seed(1)
    return {
        "images": torch.randn(B, 4, 3, H, W, generator=g),
        "intrinsics": torch.tensor(np.stack([calib[c]["K"] for c in CAMS]), dtype=torch.float32).expand(B, -1, -1, -1).clone()
        * torch.tensor([W / 256, H / 144, 1.0]).view(3, 1),
        "extrinsics": torch.tensor(np.stack([calib[c]["E"] for c in CAMS]), dtype=torch.float32).expand(B, -1, -1, -1).clone(),
        "trajectory": torch.zeros(B, 1, cfg.bev.height, cfg.bev.width),
        "bev": torch.zeros(B, 3, cfg.bev.height, cfg.bev.width),
        "town": ["Town02"] * B, "route": [0] * B, "frame": [0, 1], "segment": ["straight"] * B,
    }


def test_cvt_runs_with_a_camera_removed_and_uses_calibration(batch, one_torch_thread):
    m = _model("cvt")
    probe(m, batch)
    assert m.fixed_cameras == "" and not m.calibration_free
    inst = cat.plan_instances("camera-removed", 1, m.cameras, "front", m.fixed_cameras)[0]
    assert inst.applicable and inst.variant == ("front",)
    with torch.inference_mode():
        full = m.module(batch)
        fewer = m.module(apply_instance(batch, m.cameras, inst))
    assert fewer.shape == full.shape and not torch.equal(fewer, full)


def test_unet_camera_removed_is_not_applicable_and_calibration_cannot_reach_it(batch, one_torch_thread):
    m = _model("unet")
    probe(m, batch)
    assert m.calibration_free
    assert "exactly 4 cameras" in m.fixed_cameras
    sel = cat.make_selection(["camera-removed", "extrinsic-yaw"], [1, 2])
    passes, per_model, _ = plan([m], sel)
    removed = [i for i in per_model[m.label][0] if i.corruption == "camera-removed"]
    assert removed and all(not i.applicable and "exactly 4 cameras" in i.reason for i in removed)
    with torch.inference_mode():  # the probe's claim: the UNet's output ignores K and E
        a = m.module(batch)
        b = m.module(apply_instance(batch, m.cameras, cat.Instance("extrinsic-yaw", 3)))
    assert torch.equal(a, b)


@pytest.mark.parametrize("resize", [False, True], ids=["no-resize", "resize"])
def test_feature_cache_gives_the_same_output_and_reuses_features(batch, one_torch_thread, resize):
    # resize: the CVT resizes its images first (the fast variant); the cache keys on the images before it
    m = _model("cvt", **({"model.cvt_image_height": 48, "model.cvt_image_width": 88} if resize else {}))
    assert (m.module.net.input_hw is not None) == resize
    with torch.inference_mode():
        plain = [m.module(apply_instance(batch, CAMS, inst)) for inst in
                 (cat.CLEAN, cat.Instance("camera-crash", 1, ("front",)), cat.Instance("extrinsic-yaw", 2))]
        cache = attach(m.module.net)
        assert cache is not None and attach(_model("unet").module.net) is None
        cache.enabled = True
        cached = [m.module(apply_instance(batch, CAMS, inst)) for inst in
                  (cat.CLEAN, cat.Instance("camera-crash", 1, ("front",)), cat.Instance("extrinsic-yaw", 2))]
    for a, b in zip(plain, cached):
        assert torch.allclose(a, b, atol=1e-4), (a - b).abs().max()
    assert cache.misses == 8 + 1  # 2 frames x 4 cameras, then one black image; everything else reused
    assert cache.hits == 7 + 8  # crash: 6 unchanged + the second black image; yaw: all 8


def test_attention_merge_over_camera_partials_is_the_joint_attention(one_torch_thread):
    from bevbench.models.cvt import CrossViewAttention
    from bevbench.robustness.attention import _partial, merge

    torch.manual_seed(0)
    att = CrossViewAttention(8, 16, 2).eval()
    B, N, h, w = 2, 3, 3, 5
    feats = torch.randn(B, N, 8, h, w)
    K = torch.tensor([[40.0, 0, 32], [0, 40.0, 18], [0, 0, 1]]).expand(B, N, 3, 3)
    E = torch.eye(4).repeat(B, N, 1, 1)
    E[..., :3, 3] = torch.randn(B, N, 3)
    x = torch.randn(B, 36, 16)
    with torch.inference_mode():
        q = att.project_query(x, torch.randn(36, 2))  # [B,hd,Q,dh]
        k, v, bias = att.project_keys(feats, K, E, (36, 64))  # [B,hd,N*T,dh], [B,hd,1,N*T]
        joint = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=bias, scale=att.scale)
        T = h * w
        parts = [_partial(q, k[:, :, n * T:(n + 1) * T], v[:, :, n * T:(n + 1) * T], bias[..., n * T:(n + 1) * T], att.scale)
                 for n in range(N)]
        z = merge(torch.stack([o for o, _ in parts], 1), torch.stack([l for _, l in parts], 1))
        assert (z - joint).abs().max().item() < 1e-5
        # a removed camera = its partial left out of the merge = attention over the other cameras' tokens
        keep = torch.cat([torch.arange(T), torch.arange(2 * T, 3 * T)])
        fewer = torch.nn.functional.scaled_dot_product_attention(q, k[:, :, keep], v[:, :, keep], attn_mask=bias[..., keep],
                                                                  scale=att.scale)
        z2 = merge(torch.stack([parts[0][0], parts[2][0]], 1), torch.stack([parts[0][1], parts[2][1]], 1))
        assert (z2 - fewer).abs().max().item() < 1e-5


def test_attention_cache_gives_the_same_output_and_reuses_partials(batch, one_torch_thread):
    from bevbench.robustness.attention import attach_attention, detach_attention

    m = _model("cvt")
    insts = (cat.CLEAN, cat.BLIND, cat.Instance("camera-crash", 2, ("front", "right")), cat.Instance("frame-lost", 3),
             cat.Instance("camera-removed", 1, ("rear",)), cat.Instance("extrinsic-yaw", 2))
    with torch.inference_mode():
        plain = [m.module(apply_instance(batch, CAMS, inst, 0, m.norm)) for inst in insts]
        cache = attach(m.module.net)
        att = attach_attention(m.module.net, cache)
        assert att is not None and attach_attention(_model("unet").module.net, None) is None
        cache.enabled = True
        cached = [m.module(apply_instance(batch, CAMS, inst, 0, m.norm)) for inst in insts]
    for inst, a, b in zip(insts, plain, cached):
        assert torch.allclose(a, b, atol=1e-4), (inst, (a - b).abs().max())
    # (sample, camera) partials: clean 8 new; blind 4 new (the mean image under each camera's K, E: the same for the
    # two frames, whose route rasters, hence queries, are equal too) + 4; crash 2 new (black front and right) + 6;
    # frame-lost (seeded: 2 more black cameras) 2 new + 6; removed 6 re-used; yaw 8 new (E changed)
    assert (att.misses, att.hits) == (8 + 4 + 2 + 2 + 0 + 8, 0 + 4 + 6 + 6 + 6 + 0)
    detach_attention(m.module.net)
    assert "forward" not in m.module.net.cross_views[0].__dict__


def test_pass_dataset_applies_image_corruption_to_images_only(tmp_path):
    cfg = resolve("smoke", {"loader.camera_names": CAMS})
    root = write_synthetic_dataset(tmp_path / "d", [("Town02", 0)], 3, bev=cfg.bev)
    base = BevDataModule(cfg, root).split_dataset("Town02:00")
    passes = [Pass("clean"), Pass("image", 0, "fog", 2), Pass("image", 0, "gaussian-noise", 3)]
    ds = PassDataset([base], passes, CAMS, seed=0)
    for i in range(3):
        clean, fog, noise = ds[(0, i)], ds[(1, i)], ds[(2, i)]
        assert torch.equal(clean["images"], base[i]["images"])
        for other in (fog, noise):
            assert not torch.equal(other["images"], clean["images"])
            assert other["images"].dtype == torch.uint8 and other["images"].shape == clean["images"].shape
            for k in ("intrinsics", "extrinsics", "bev", "trajectory"):
                assert torch.equal(other[k], clean[k]), k
            assert (other["town"], other["route"], other["frame"]) == (clean["town"], clean["route"], clean["frame"])
    assert torch.equal(PassDataset([base], passes, CAMS, seed=0)[(1, 2)]["images"], ds[(1, 2)]["images"])


def test_frame_subset_is_evenly_spaced():
    assert frame_subset(10, 0).tolist() == list(range(10))
    assert frame_subset(10, 20).tolist() == list(range(10))
    assert frame_subset(101, 5).tolist() == [0, 25, 50, 75, 100]
