"""The OpenVINO engine checks of ``test_robustness_engine.py``, run in a child process each
(``python tests/engine_checks.py NAME [ARGS]``, or several as ``many NAME[:ARG...] ...``; exit 0 = passed): OpenVINO's runtime (its TBB thread pool, its
compiled models) then never lives in the long pytest process, so whatever it leaves behind cannot touch the
tests after it."""
from __future__ import annotations

import copy
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bevbench.config import resolve  # noqa: E402
from bevbench.models.fold import fold_batchnorm  # noqa: E402
from bevbench.robustness import catalogue as cat  # noqa: E402
from bevbench.robustness.cache import attach  # noqa: E402
from bevbench.robustness.engine import OpenVinoEncoder, apply_engine, detach  # noqa: E402
from bevbench.robustness.ops import apply_instance  # noqa: E402
from bevbench.training.module import BevModule  # noqa: E402

CAMS = ["left", "front", "right", "rear"]


def _net(name: str, **overrides):
    torch.manual_seed(0)
    module = BevModule(resolve("smoke", {"model.name": name, "loader.cameras": 4, **overrides}).to_dict()).eval()
    fold_batchnorm(module)
    return module


def features(resize: str) -> None:
    """The encoder gives torch's features: fp32 to float rounding at any batch size, bf16 close but not equal."""
    resize = resize == "1"
    net = _net("cvt", **({"model.cvt_image_height": 48, "model.cvt_image_width": 88} if resize else {})).net
    assert (net.input_hw is not None) == resize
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
    enc.close()
    try:
        enc(x)
    except RuntimeError as exc:
        assert "closed" in str(exc)
    else:
        raise AssertionError("a closed encoder ran")


def generic() -> None:
    """Any network with the per-image contract (``backbone``, ``resize_images``, ``encode_images``), not only the CVT: its
    backbone converted, its own resize kept in torch, the features torch's; the cache wraps it; detach restores it."""
    from test_robustness_device import PerImageNet

    cfg = resolve("smoke")
    torch.manual_seed(0)
    net = PerImageNet((cfg.bev.height, cfg.bev.width)).eval()
    x = torch.rand(5, 3, *net.image_hw, generator=torch.Generator().manual_seed(4))
    with torch.inference_mode():
        ref = net.encode_images(x)  # list of [5,8,16,28]
        assert apply_engine("per-image", net, "openvino", "32-true", 1) is None
        assert isinstance(net.__dict__["encode_images"], OpenVinoEncoder)
        got = net.encode_images(x)
        assert [g.shape for g in got] == [r.shape for r in ref]
        assert max((g - r).abs().max().item() for g, r in zip(got, ref)) <= 1e-5
        fc = attach(net)
        assert fc is not None and isinstance(fc.inner, OpenVinoEncoder)
    detach(net)
    assert "encode_images" not in net.__dict__


def cache() -> None:
    """The feature cache wraps the OpenVINO encoder (same outputs, same hit counts); detach restores the net."""
    from synthetic_batch import synthetic_batch

    module = _net("cvt")
    batch = synthetic_batch(resolve("smoke"), 4, 2, seed=1)
    insts = (cat.CLEAN, cat.Instance("camera-crash", 1, ("front",)), cat.Instance("extrinsic-yaw", 2))
    with torch.inference_mode():
        plain = [module(apply_instance(batch, CAMS, i)) for i in insts]
        assert apply_engine("cvt", module.net, "openvino", "32-true", 1) is None
        encoder = module.net.encode_images
        assert isinstance(encoder, OpenVinoEncoder)
        fc = attach(module.net)
        assert fc.inner is encoder and module.net.encode_images is fc
        fc.enabled = True
        cached = [module(apply_instance(batch, CAMS, i)) for i in insts]
        detach(module.net)
        assert "encode_images" not in module.net.__dict__ and encoder.compiled is None
        again = module(batch)  # torch's own encoder again
    for a, b in zip(plain, cached):
        assert (a - b).abs().max().item() < 1e-4
    assert torch.equal(again, plain[0])
    assert (fc.misses, fc.hits) == (9, 15)  # as with torch's encoder: 8 images, then one black one


def unet() -> None:
    """The UNet stays in torch, untouched, with a note; engine torch changes nothing."""
    module = _net("unet")
    before = copy.deepcopy(module.net)
    note = apply_engine("unet-focal-4cam", module.net, "openvino", "32-true", 1)
    assert note.startswith("unet-focal-4cam: runs in torch") and "encode_images" not in module.net.__dict__
    assert all(torch.equal(a, b) for a, b in zip(before.state_dict().values(), module.net.state_dict().values()))
    cvt = _net("cvt").net
    assert apply_engine("cvt", cvt, "torch", "32-true", 1) is None and "encode_images" not in cvt.__dict__


def sweep(uri: str, out: str) -> None:
    """On the smoke sweep, --engine openvino gives torch's IoUs (fp32), the same forward count, the UNet note."""
    from bevbench.cli import main

    def run(folder, *extra):
        argv = ["robustness", "--town", "Town02", "--tracking-uri", uri, "--out", str(folder), "--frames", "2",
                "--corruptions", "camera-crash", "extrinsic-yaw", "fog", "--severities", "3", "--workers", "0",
                "--threads", "1", "--no-log", *extra]
        assert main(argv) == 0
        js = json.loads((Path(folder) / "robustness.json").read_text())
        return js, {(r["model"], r["corruption"], r["variant"]): {k: v for k, v in r.items() if k.startswith("iou_")}
                    for r in js["variants"]}

    ref_js, ref = run(Path(out) / "torch")
    ov_js, got = run(Path(out) / "openvino", "--engine", "openvino")
    assert ref_js["runtime"]["engine"] == "torch" and ov_js["runtime"]["engine"] == "openvino"
    assert got.keys() == ref.keys()
    diff = max(abs(got[k][c] - ref[k][c]) for k in ref for c in ref[k] if ref[k][c] == ref[k][c])
    assert diff <= 1e-3, diff
    assert any("runs in torch under --engine openvino" in n for n in ov_js["notes"])
    assert ov_js["runtime"]["forward_calls"] == ref_js["runtime"]["forward_calls"]


def many(*specs: str) -> None:
    """Several checks in this one process (``NAME[:ARG...]`` each, e.g. ``features:0 cache``), one OpenVINO import
    for all: prints one ``RESULT {json}`` line mapping each spec to "ok" or its traceback; exit 1 if any failed."""
    import traceback

    results = {}
    for spec in specs:
        name, *args = spec.split(":")
        try:
            globals()[name](*args)
            results[spec] = "ok"
        except Exception:  # noqa: BLE001 - reported per check to the test that asked for it
            results[spec] = traceback.format_exc()
    print("RESULT " + json.dumps(results))
    if any(v != "ok" for v in results.values()):
        sys.exit(1)


if __name__ == "__main__":
    torch.set_num_threads(1)
    globals()[sys.argv[1]](*sys.argv[2:])
