"""CVT and UNet on the smoke preset sizes: shapes, training steps, camera geometry, any number of cameras."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torchvision.ops import sigmoid_focal_loss

from bevbench.config import PRESETS, apply_overrides, resolve
from bevbench.errors import BevbenchError
from bevbench.geometry import carla_matrix, intrinsics_from_fov, pixel_rays_ego
from bevbench.config.model import canonical_key, set_model_key
from bevbench.models import build_model, count_parameters, names
from bevbench.models.cvt import feature_rays

CFG = resolve("smoke")
H, W = CFG.loader.image_height, CFG.loader.image_width
BH, BW = CFG.bev.height, CFG.bev.width
POSES = [  # the study's rig + one extra camera (5 cameras)
    (1.2, -0.25, 1.3, 0.0, -45.0, 0.0),
    (1.2, 0.0, 1.3, 0.0, 0.0, 0.0),
    (1.2, 0.25, 1.3, 0.0, 45.0, 0.0),
    (-1.5, 0.0, 1.3, 0.0, 180.0, 0.0),
    (0.0, 0.9, 1.6, -10.0, 90.0, 0.0),
]


def make_batch(n: int, b: int = 1, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor(intrinsics_from_fov(90.0, W, H), dtype=torch.float32)
    E = torch.stack([torch.tensor(carla_matrix(*p), dtype=torch.float32) for p in POSES[:n]])
    return {
        "images": torch.randn(b, n, 3, H, W, generator=g),
        "intrinsics": K.expand(b, n, 3, 3).clone(),
        "extrinsics": E.expand(b, n, 4, 4).clone(),
        "trajectory": (torch.rand(b, 1, BH, BW, generator=g) > 0.9).float(),
        "bev": (torch.rand(b, 3, BH, BW, generator=g) > 0.5).float(),
    }


def model_cfg(name: str, **kw):
    """The smoke preset's model section for model ``name`` with ``model.<key>`` overrides (old flat names too)."""
    cfg = copy.deepcopy(CFG.model)
    cfg.name = name
    for k, v in kw.items():
        set_model_key(cfg, canonical_key(f"model.{k}"), v)
    return cfg



pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def cvt():
    torch.manual_seed(0)
    return build_model(model_cfg("cvt"), CFG.bev, 4, (H, W)).eval()


def train_steps(model, batch, steps: int = 3) -> list[float]:
    """A few AdamW steps on one batch; returns the losses. Asserts every parameter got a gradient."""
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for step in range(steps):
        opt.zero_grad()
        logits = model(batch)
        assert logits.shape == batch["bev"].shape
        loss = sigmoid_focal_loss(logits, batch["bev"], reduction="mean")
        loss.backward()
        if step == 0:
            missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
            assert not missing, f"no/bad gradient for {missing[:5]}"
            dead = [n for n, p in model.named_parameters() if p.grad.abs().sum() == 0]
            assert len(dead) == 0, f"zero gradient for {dead[:5]}"
        opt.step()
        losses.append(loss.item())
    return losses


def test_registry_and_unknown_name():
    assert {"cvt", "unet"} <= set(names())
    bad = model_cfg("cvt")
    bad.name = "resnet"
    with pytest.raises(BevbenchError, match=r"model\.name.*'resnet'.*cvt.*unet"):
        build_model(bad, CFG.bev, 4, (H, W))
    with pytest.raises(BevbenchError, match="model.cvt.trajectory"):
        build_model(model_cfg("cvt", trajectory="lidar"), CFG.bev, 4, (H, W))
    with pytest.raises(BevbenchError, match="model.cvt.dim"):
        build_model(model_cfg("cvt", dim=30, heads=4), CFG.bev, 4, (H, W))


def test_feature_rays_match_geometry_reference():
    K = intrinsics_from_fov(90.0, 16, 8)
    E = carla_matrix(*POSES[0])
    d, c = feature_rays(torch.tensor(K)[None, None], torch.tensor(E)[None, None], (8, 16), (8, 16))
    ref_d, ref_c = pixel_rays_ego(K, E, 16, 8)
    d = d[0, 0].reshape(8, 16, 3)
    d = d / d.norm(dim=-1, keepdim=True)
    np.testing.assert_allclose(d.numpy(), ref_d, atol=1e-9)
    np.testing.assert_allclose(c[0, 0].numpy(), ref_c)
    # a 2x2 feature map of the front camera: cell centres sit at image quarter points, rays fan left/right
    Ef = carla_matrix(*POSES[1])
    d, _ = feature_rays(torch.tensor(K)[None, None], torch.tensor(Ef)[None, None], (8, 16), (2, 2))
    d = d[0, 0]  # [4,3] ego: x forward, y right, z up
    assert (d[:, 0] > 0).all()
    assert d[0, 1] < 0 < d[1, 1] and d[0, 2] > 0 > d[2, 2]  # top-left: left & up; bottom: down


def test_cvt_trains_on_smoke_sizes():
    torch.manual_seed(0)
    model = build_model(model_cfg("cvt"), CFG.bev, 4, (H, W))
    losses = train_steps(model, make_batch(4, b=1))
    assert losses[-1] < losses[0]


def test_cvt_pseudo_camera_trajectory_trains_and_is_used():
    torch.manual_seed(0)
    model = build_model(model_cfg("cvt", trajectory="camera"), CFG.bev, 3, (H, W))
    batch = make_batch(3, b=1)
    losses = train_steps(model, batch, steps=2)
    assert losses[-1] < losses[0]
    model.eval()
    other = dict(batch, trajectory=torch.flip(batch["trajectory"], dims=[-1]))
    with torch.no_grad():
        assert (model(batch) - model(other)).abs().max() > 1e-4


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_cvt_any_number_of_cameras(cvt, n):
    with torch.no_grad():
        out = cvt(make_batch(n))
    assert out.shape == (1, 3, BH, BW) and torch.isfinite(out).all()


def test_cvt_camera_permutation_invariance_and_geometry_sensitivity(cvt):
    batch = make_batch(4, seed=1)
    perm = torch.tensor([2, 0, 3, 1])
    shuffled = {k: (v[:, perm] if k in ("images", "intrinsics", "extrinsics") else v) for k, v in batch.items()}
    moved = {k: v.clone() for k, v in batch.items()}
    moved["extrinsics"][0, 1] = torch.tensor(carla_matrix(1.2, 0.0, 1.3, 0.0, 20.0, 0.0), dtype=torch.float32)
    traj = dict(batch, trajectory=torch.roll(batch["trajectory"], 7, dims=-2))
    with torch.no_grad():
        ref = cvt(batch)
        perm_err = (cvt(shuffled) - ref).abs().max()
        torch.testing.assert_close(cvt(shuffled), ref, atol=1e-5, rtol=1e-5)
        # at init attention is near-uniform, so geometry moves the output by ~1e-4 (vs ~1e-7 float noise):
        # require the change to clear both the invariance tolerance and 100x the permutation noise
        moved_err = (cvt(moved) - ref).abs().max()  # one camera's extrinsics changed (yaw 0 -> 20 deg)
        assert moved_err > 1e-5 and moved_err > 100 * perm_err
        wrong = dict(batch, images=batch["images"][:, perm])  # images shuffled without their calibration
        assert (cvt(wrong) - ref).abs().max() > 100 * perm_err
        assert (cvt(traj) - ref).abs().max() > 1e-4  # the trajectory raster conditions the query


def test_cvt_non_square_grid_and_parameter_budget():
    bev = copy.deepcopy(CFG.bev)
    bev.height, bev.width = 48, 40
    model = build_model(model_cfg("cvt"), bev, 4, (H, W)).eval()
    with torch.no_grad():
        out = model(dict(make_batch(2), trajectory=torch.zeros(1, 1, 48, 40)))
    assert out.shape == (1, 3, 48, 40)
    for variant, lo, hi in (("study", 2.3e6, 2.45e6), ("fast", 1.95e6, 2.05e6)):  # docs/models.md: 2.36 M, 2.00 M
        paper = resolve("paper", {"model.variant": variant})
        full = build_model(paper.model, paper.bev, 4, (paper.loader.image_height, paper.loader.image_width), init_weights=False)
        assert lo < count_parameters(full) < hi, variant  # backbone 1.33 M + CVT head
        assert count_parameters(full.backbone) == 1_329_260  # taps (2, 4) and (3, 4) keep the same four blocks


def test_paper_preset_is_the_study_protocol():
    cfg = resolve("paper")
    m, t = cfg.model, cfg.train
    assert (cfg.loader.image_height, cfg.loader.image_width) == (144, 256)  # the renders, no resize
    assert (m.backbone, m.pretrained) == ("efficientnet_b4", "imagenet")  # the study's ImageNet-pretrained B4
    c = m.cvt
    assert (m.variant, c.image_height, c.image_width) == ("study", 0, 0)
    assert c.taps == [2, 4] and c.refine_blocks == 2  # official reduction_2 / reduction_4, middle [2, 2]
    assert (c.dim, c.heads, c.bev_query, c.decoder_channels) == (128, 4, 24, [128, 128, 64])
    assert (cfg.bev.height, cfg.bev.width) == (192, 192) and c.bev_query * 2 ** len(c.decoder_channels) == 192
    assert (t.lr, t.weight_decay, t.pct_start, t.div_factor, t.final_div_factor, t.epochs) == (4e-3, 1e-7, 0.3, 10, 10, 50)
    assert resolve("paper").to_dict() == resolve("paper", {"model.variant": "study"}).to_dict()
    model = build_model(m, cfg.bev, 4, (144, 256), init_weights=False)  # no hub here: the architecture only
    assert model.backbone.reductions == [4, 16] and model.backbone.channels == [32, 112] and model.input_hw is None


def test_model_variant_is_a_bundle_explicit_keys_win():
    fast = resolve("paper", {"model.variant": "fast"})
    assert (fast.model.cvt.image_height, fast.model.cvt.image_width) == (112, 200)
    assert fast.model.cvt.taps == [3, 4] and fast.model.cvt.decoder_channels == [64, 32, 16]
    assert (fast.loader.image_height, fast.loader.image_width) == (144, 256)  # the data is the same
    assert fast.flat()["model.variant"] == "fast"  # the logged config names the variant and its values
    quick = resolve("quick")  # the quick preset uses the fast variant; its own keys apply on top
    assert quick.model.variant == "fast" and quick.model.cvt.taps == [3, 4]
    assert quick.model.cvt.decoder_channels == PRESETS["quick"]["model.cvt.decoder_channels"]  # not the variant's [64, 32, 16]
    mixed = resolve("quick", {"model.cvt.taps": "2,4"})  # an explicit key overrides the variant's value
    assert mixed.model.variant == "fast" and mixed.model.cvt.taps == [2, 4] and mixed.model.cvt.image_width == 200
    legacy = resolve("quick", {"model.cvt_taps": "2,4"})  # the key's name before the registry still works
    assert legacy.to_dict() == mixed.to_dict()
    study = resolve("quick", {"model.variant": "study"})  # the user's variant beats the preset's
    assert (study.model.variant, study.model.cvt.taps, study.model.cvt.image_height) == ("study", [2, 4], 0)
    assert study.model.cvt.decoder_channels == quick.model.cvt.decoder_channels  # quick's own key still applies
    switched = apply_overrides(quick, {"model.variant": "study"})  # e.g. a sweep entry: the whole bundle switches
    c = switched.model.cvt
    assert (c.taps, c.image_width, c.decoder_channels) == ([2, 4], 0, [128, 128, 64])
    assert apply_overrides(CFG, {"model.variant": "study"}).to_dict() == CFG.to_dict()  # same variant: no change
    with pytest.raises(BevbenchError, match=r"model\.variant.*'turbo'.*fast, study"):
        resolve("paper", {"model.variant": "turbo"})
    with pytest.raises(BevbenchError, match="model.cvt.image_height"):
        build_model(model_cfg("cvt", cvt_image_height=32, cvt_image_width=0), CFG.bev, 4, (H, W))


def test_fast_variant_resizes_inside_with_rays_of_the_input_pixels():
    """The CVT's own resize = the loader resizing images and rescaling K: same rays, same output."""
    torch.manual_seed(0)
    model = build_model(model_cfg("cvt", cvt_image_height=H // 2, cvt_image_width=W // 2, cvt_taps=[3, 4]),
                        CFG.bev, 4, (H, W)).eval()
    seen = []
    model.backbone.register_forward_pre_hook(lambda mod, args: seen.append(tuple(args[0].shape[-2:])))
    batch = make_batch(4, seed=3)
    small = dict(batch)
    small["images"] = torch.nn.functional.interpolate(batch["images"].flatten(0, 1), size=(H // 2, W // 2), mode="bilinear",
                                                      align_corners=False, antialias=True).reshape(1, 4, 3, H // 2, W // 2)
    small["intrinsics"] = batch["intrinsics"] * torch.tensor([0.5, 0.5, 1.0])[:, None]  # K of the half-size images
    with torch.no_grad():
        out, ref = model(batch), model(small)
    assert seen == [(H // 2, W // 2)] * 2
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
    wrong = dict(small, intrinsics=batch["intrinsics"])  # K not matching the images: different rays, different output
    with torch.no_grad():
        assert (model(wrong) - ref).abs().max() > 1e-5


def test_unet_trains_and_checks_camera_count():
    torch.manual_seed(0)
    model = build_model(model_cfg("unet"), CFG.bev, 4, (H, W))
    assert model.encoder.model.conv_stem.in_channels == 13  # 3 N + 1
    batch = make_batch(4, b=2)
    losses = train_steps(model, batch)
    assert losses[-1] < losses[0]
    model.eval()
    with torch.no_grad():
        assert (model(batch) - model(dict(batch, trajectory=1 - batch["trajectory"]))).abs().max() > 1e-4
    with pytest.raises(BevbenchError, match="images"):
        model(make_batch(3))
