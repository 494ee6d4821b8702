"""``--engine openvino``: the CVT's backbone in OpenVINO Runtime gives the features torch gives (fp32 to float
rounding, bf16 close), the feature cache wraps it unchanged, the UNet stays in torch with a note, and on the
smoke sweep the robustness numbers equal torch's; an unknown engine or a missing OpenVINO is one line."""
from __future__ import annotations

import copy
import sys
from pathlib import Path

import pytest
import torch

from bevbench.config import resolve
from bevbench.errors import BevbenchError
from bevbench.models.fold import fold_batchnorm
from bevbench.robustness import catalogue as cat
from bevbench.robustness.cache import attach
from bevbench.robustness.engine import OpenVinoEncoder, apply_engine, check_engine
from bevbench.robustness.ops import apply_instance
from bevbench.training.module import BevModule

CAMS = ["left", "front", "right", "rear"]
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def _net(name: str, **overrides):
    torch.manual_seed(0)
    module = BevModule(resolve("smoke", {"model.name": name, "loader.cameras": 4, **overrides}).to_dict()).eval()
    fold_batchnorm(module)
    return module


def _batch(B: int = 2) -> dict:
    from synthetic_batch import synthetic_batch

    return synthetic_batch(resolve("smoke"), 4, B, seed=1)


@pytest.mark.parametrize("resize", [False, True])
def test_openvino_encoder_gives_torch_features(resize, one_torch_thread):
    net = _net("cvt", **({"model.cvt_image_height": 48, "model.cvt_image_width": 88} if resize else {})).net
    cfg = resolve("smoke")
    x = torch.rand(6, 3, cfg.loader.image_height, cfg.loader.image_width, generator=torch.Generator().manual_seed(2))
    with torch.inference_mode():
        ref = net.encode_images(x)  # list of [6,C_s,H_s,W_s]
        enc = OpenVinoEncoder(net, "32-true", 1)
        for n in (6, 1, 5):  # the batch dimension is dynamic (cache misses vary)
            got = enc(x[:n])
            assert [g.shape for g in got] == [r[:n].shape for r in ref]
            for g, r in zip(got, ref):
                assert (g - r[:n]).abs().max().item() <= 1e-5 * max(1.0, r.abs().max().item())
        bf16 = OpenVinoEncoder(net, "bf16-mixed", 1)(x)
    for g, r in zip(bf16, ref):
        scale = r.abs().max().item()
        assert (g - r).abs().max().item() <= 0.05 * scale and not torch.equal(g, r)  # bf16: close, not exact


def test_feature_cache_wraps_the_openvino_encoder(one_torch_thread):
    module = _net("cvt")
    batch = _batch()
    insts = (cat.CLEAN, cat.Instance("camera-crash", 1, ("front",)), cat.Instance("extrinsic-yaw", 2))
    with torch.inference_mode():
        plain = [module(apply_instance(batch, CAMS, i)) for i in insts]
        assert apply_engine("cvt", module.net, "openvino", "32-true", 1) is None
        encoder = module.net.encode_images
        assert isinstance(encoder, OpenVinoEncoder)
        cache = attach(module.net)
        assert cache.inner is encoder and module.net.encode_images is cache
        cache.enabled = True
        cached = [module(apply_instance(batch, CAMS, i)) for i in insts]
    for a, b in zip(plain, cached):
        assert (a - b).abs().max().item() < 1e-4
    assert (cache.misses, cache.hits) == (9, 15)  # as with torch's encoder: 8 images, then one black one
    assert "encode_images" not in module.state_dict() and len(module.state_dict()) == len(_net("cvt").state_dict())


def test_unet_stays_in_torch_with_a_note():
    module = _net("unet")
    before = copy.deepcopy(module.net)
    note = apply_engine("unet-focal-4cam", module.net, "openvino", "32-true", 1)
    assert note.startswith("unet-focal-4cam: runs in torch") and "encode_images" not in module.net.__dict__
    assert all(torch.equal(a, b) for a, b in zip(before.state_dict().values(), module.net.state_dict().values()))
    assert apply_engine("cvt", _net("cvt").net, "torch", "32-true", 1) is None


def test_openvino_engine_on_the_smoke_sweep(smoke_sweep, tmp_path):
    import json

    from bevbench.cli import main

    def run(out, *extra):
        argv = ["robustness", "--town", "Town02", "--tracking-uri", smoke_sweep["uri"], "--out", str(out), "--frames", "2",
                "--corruptions", "camera-crash", "extrinsic-yaw", "fog", "--severities", "3", "--workers", "0",
                "--threads", "1", "--no-log", *extra]
        assert main(argv) == 0
        js = json.loads((out / "robustness.json").read_text())
        return js, {(r["model"], r["corruption"], r["variant"]): {k: v for k, v in r.items() if k.startswith("iou_")}
                    for r in js["variants"]}

    ref_js, ref = run(tmp_path / "torch")
    ov_js, got = run(tmp_path / "openvino", "--engine", "openvino")
    assert ref_js["runtime"]["engine"] == "torch" and ov_js["runtime"]["engine"] == "openvino"
    assert got.keys() == ref.keys()
    diff = max(abs(got[k][c] - ref[k][c]) for k in ref for c in ref[k] if ref[k][c] == ref[k][c])
    assert diff <= 1e-3, diff
    assert any("runs in torch under --engine openvino" in n for n in ov_js["notes"])
    assert ov_js["runtime"]["forward_calls"] == ref_js["runtime"]["forward_calls"]


def test_unknown_engine_and_missing_openvino_are_one_line(smoke_sweep, tmp_path, monkeypatch, capsys):
    from bevbench.cli import main

    assert check_engine("openvino") == "openvino"
    with pytest.raises(BevbenchError, match="--engine"):
        check_engine("tensorrt")
    monkeypatch.setitem(sys.modules, "openvino", None)  # import openvino -> ImportError
    code = main(["robustness", "--town", "Town02", "--tracking-uri", smoke_sweep["uri"], "--out", str(tmp_path / "r"),
                 "--engine", "openvino", "--no-log"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--engine" in err[0] and "bevbench[openvino]" in err[0], err
    assert not (tmp_path / "r").exists()
