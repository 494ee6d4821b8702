"""The fast path of the robustness pass: BatchNorm folding gives the same logits, the backbone in chunks the same
features, bf16 autocast stays close to fp32, and the models split over 2 CPU processes give the same
robustness.json numbers as one process."""
from __future__ import annotations

import copy
import sys
from pathlib import Path

import pytest
import torch

from bevbench.config import resolve
from bevbench.models.fold import fold_batchnorm
from bevbench.training.module import BevModule

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def _module(name: str) -> BevModule:
    torch.manual_seed(0)
    module = BevModule(resolve("smoke", {"model.name": name, "loader.cameras": 4}).to_dict()).eval()
    g = torch.Generator().manual_seed(3)
    for m in module.modules():  # trained-looking statistics, so that folding has something to fold
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.2)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(m.num_features, generator=g) * 0.1)
    return module


@pytest.mark.parametrize("name", ["cvt", "unet"])
def test_folded_model_gives_the_same_logits(name, one_torch_thread):
    from synthetic_batch import synthetic_batch

    module = _module(name)
    batch = synthetic_batch(resolve("smoke"), 4, 2, seed=1)
    folded = copy.deepcopy(module)
    n = fold_batchnorm(folded)
    assert n > 30  # every conv -> BN pair of the EfficientNet (Lite0 at smoke) and the decoder
    encoder = folded.net.backbone if name == "cvt" else folded.net.encoder
    assert not [m for m in encoder.modules() if isinstance(m, torch.nn.BatchNorm2d)]  # none left in the EfficientNet
    acts = [m for m in encoder.modules() if isinstance(m, (torch.nn.SiLU, torch.nn.ReLU6))]
    assert acts  # timm's BatchNormAct2d: the activation (Lite0's ReLU6) is kept
    with torch.inference_mode():
        ref, out = module(batch), folded(batch)  # [B,3,h,w] logits
    assert ref.shape == out.shape
    assert (ref - out).abs().max().item() < 1e-4
    with pytest.raises(ValueError, match="eval mode"):
        fold_batchnorm(copy.deepcopy(module).train())


CORRUPTIONS = ["camera-crash", "extrinsic-yaw", "fog"]


def _robustness(smoke_sweep, out: Path, *extra: str) -> dict:
    import json

    from bevbench.cli import main

    argv = ["robustness", "--town", "Town02", "--tracking-uri", smoke_sweep["uri"], "--out", str(out), "--frames", "2",
            "--corruptions", *CORRUPTIONS, "--severities", "3", "--workers", "0", "--threads", "1", "--no-log", *extra]
    assert main(argv) == 0
    return json.loads((out / "robustness.json").read_text())


def _ious(js: dict) -> dict:
    return {(r["model"], r["corruption"], r["severity"], r["variant"]): {k: v for k, v in r.items() if k.startswith("iou_")}
            for r in js["variants"]}


def test_devices_2_and_bf16_on_the_smoke_sweep(smoke_sweep, tmp_path):
    one = _robustness(smoke_sweep, tmp_path / "one", "--accelerator", "cpu")  # explicit cpu = the default here
    assert one["runtime"]["accelerator"] == "cpu"
    two = _robustness(smoke_sweep, tmp_path / "two", "--devices", "2")
    assert one["runtime"]["fold"] and one["runtime"]["precision"] == "32-true" and two["runtime"]["devices"] == 2
    assert len(two["runtime"]["per_rank"]) == 2
    assert [r["model"] for r in two["variants"]] == [r["model"] for r in one["variants"]]  # model order kept
    assert _ious(two) == _ious(one)  # the same numbers from 2 processes
    assert two["results"] == one["results"] and two["summary"] == one["summary"]
    assert two["runtime"]["forward_calls"] == one["runtime"]["forward_calls"]
    assert one["runtime"]["encoder_batch"] == 8  # the default; 2 frames x 4 cameras fit one call
    unfolded = _robustness(smoke_sweep, tmp_path / "unfolded", "--no-fold", "--encoder-batch", "3")  # 8 images: 3 + 3 + 2
    bf16 = _robustness(smoke_sweep, tmp_path / "bf16", "--precision", "bf16-mixed")
    assert not unfolded["runtime"]["fold"] and bf16["runtime"]["precision"] == "bf16-mixed"
    assert unfolded["runtime"]["encoder_batch"] == 3
    ref = _ious(one)
    for other, tol in ((unfolded, 1e-3), (bf16, 0.05)):
        got = _ious(other)
        assert got.keys() == ref.keys()
        diff = max(abs(got[k][c] - ref[k][c]) for k in ref for c in ref[k] if ref[k][c] == ref[k][c])
        assert diff <= tol, diff


def test_encoder_batch_calls_the_backbone_in_chunks_with_the_same_features(one_torch_thread):
    from synthetic_batch import synthetic_batch

    from bevbench.robustness.cache import attach
    from bevbench.robustness.engine import ChunkedEncoder, apply_engine, check_encoder_batch, detach

    module = _module("cvt")
    fold_batchnorm(module)
    net = module.net
    batch = synthetic_batch(resolve("smoke"), 4, 3, seed=2)  # 3 frames x 4 cameras = 12 images
    images = batch["images"].flatten(0, 1)
    sizes = []

    def spy(x):
        sizes.append(x.shape[0])
        return net.encode_images(x)

    with torch.inference_mode():
        whole = net.encode_images(images)
        ref = net(batch)
        chunked = ChunkedEncoder(spy, 5)(images)
        assert sizes == [5, 5, 2]
        assert [f.shape for f in chunked] == [f.shape for f in whole]
        assert max((a - b).abs().max().item() for a, b in zip(chunked, whole)) < 1e-5
        assert apply_engine("cvt", net, "torch", "32-true", 1, encoder_batch=5) is None
        assert isinstance(net.__dict__["encode_images"], ChunkedEncoder)
        cache = attach(net)
        cache.enabled = True
        assert (net(batch) - ref).abs().max().item() < 1e-4  # cache -> chunks -> the backbone
        assert cache.misses == 12
    detach(net)
    assert "encode_images" not in net.__dict__  # the network's own method is back
    unet = _module("unet").net
    assert apply_engine("unet", unet, "torch", "32-true", 1, encoder_batch=5) is None and "encode_images" not in unet.__dict__
    assert check_encoder_batch(0) == 0 and check_encoder_batch(8) == 8
    from bevbench.errors import BevbenchError

    with pytest.raises(BevbenchError, match="--encoder-batch"):
        check_encoder_batch(-1)
    with pytest.raises(ValueError):
        ChunkedEncoder(spy, 0)


def test_a_failed_run_leaves_the_networks_as_they_came(tmp_path, one_torch_thread):
    from bevbench.data.synthetic import write_synthetic_dataset
    from bevbench.errors import BevbenchError
    from bevbench.robustness import catalogue as cat
    from bevbench.robustness.runner import LoadedModel, evaluate_models

    cfg = resolve("smoke")
    data = write_synthetic_dataset(tmp_path / "data", [("Town02", 0)], 2, rig=cfg.rig, bev=cfg.bev)
    module = _module("cvt")
    models = [LoadedModel("cvt", "run", module, ["left", "front", "right", "rear"], 0.5)]
    sel = cat.make_selection(["camera-crash", "night"], [1], scenes=[f"night={tmp_path / 'no-such-dir'}"])
    with pytest.raises(BevbenchError, match="not a bevbench dataset"):  # raised after the engine and cache are on
        evaluate_models(models, data, "Town02", sel, frames=2, workers=0, encoder_batch=3)
    assert "encode_images" not in module.net.__dict__ and models[0].cache is None


def test_bad_precision_and_devices_are_user_errors():
    from bevbench.errors import BevbenchError
    from bevbench.robustness.runner import check_precision

    assert check_precision("32") == "32-true" and check_precision("bf16-mixed") == "bf16-mixed"
    with pytest.raises(BevbenchError, match="--precision"):
        check_precision("16-mixed")


def test_each_pass_is_shared_out_evenly_over_the_ranks():
    from bevbench.robustness.evaluate import share

    n, size = 60, 8  # 8 batches per pass, the last of 4 frames
    batches = [[(p, i) for i in range(a, min(a + size, n))] for p in range(3) for a in range(0, n, size)]
    parts = [share(batches, (r, 2)) for r in range(2)]
    assert sorted(b[0] for part in parts for b in part) == sorted(b[0] for b in batches)  # each batch once
    for p in range(3):  # every pass split to one batch, the short one to the rank behind
        frames = [sum(len(b) for b in part if b[0][0] == p) for part in parts]
        assert sorted(frames) == [28, 32]
    assert [sum(len(b) for b in part) for part in parts] in ([92, 88], [88, 92])
    assert share(batches, (0, 1)) == batches and share(batches[:1], (1, 2)) == []


def test_a_bad_file_in_one_ranks_share_stops_every_rank_with_one_line(tmp_path):
    """Under --devices 2 a corrupt JPEG that only rank 1 reads (the second batch of the clean pass) ends the run on
    both ranks with that file's error, instead of leaving rank 0 waiting at the reduce."""
    from bevbench.data.synthetic import write_synthetic_dataset
    from bevbench.errors import BevbenchError
    from bevbench.robustness import catalogue as cat
    from bevbench.robustness.parallel import evaluate_parallel
    from bevbench.robustness.runner import LoadedModel

    cfg = resolve("smoke")
    data = write_synthetic_dataset(tmp_path / "data", [("Town02", 0)], 16, rig=cfg.rig, bev=cfg.bev)
    bad = Path(data) / "Town02" / "route_00" / "images" / "front" / "000012.jpg"
    bad.write_bytes(b"\xff\xd8 not a jpeg")
    models = [LoadedModel("cvt", "run", _module("cvt"), ["left", "front", "right", "rear"], 0.5)]
    with pytest.raises(BevbenchError, match="000012.jpg") as err:
        evaluate_parallel(models, data, "Town02", cat.make_selection(["camera-crash"], [1]), devices=2, threads=1,
                          workers=0, frames=0, batch_size=8)
    assert "failed:" not in str(err.value) and "\n" not in str(err.value)  # the reading rank's own one line
