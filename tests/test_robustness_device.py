"""Where and how a robustness run feeds each model: ``--accelerator`` (the CPU path here; the GPU path in a test that
skips without CUDA), each model's own image normalisation (an exact re-normalisation for a model whose statistics
differ from the loader's), and any network with a per-image ``encode_images`` getting the feature cache."""
from __future__ import annotations

import ast
import copy
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from bevbench.config import resolve
from bevbench.data.dataset import IMAGENET, finalize_batch
from bevbench.errors import BevbenchError
from bevbench.robustness import catalogue as cat
from bevbench.robustness.device import autocast, resolve_accelerator
from bevbench.robustness.evaluate import LoadedModel, _model_batch, _per_norm, evaluate_models, loader_normalisation, renormalise
from bevbench.training.module import BevModule

CAMS = ["left", "front", "right", "rear"]
LITE = ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5))  # tf_efficientnet_lite*'s normalisation
NO_CUDA = not torch.cuda.is_available()


# ----------------------------------------------------------------------------------------------- accelerator
@pytest.mark.skipif(not NO_CUDA, reason="auto is gpu on a machine with CUDA")
def test_auto_is_cpu_without_cuda_and_gpu_is_a_one_line_error():
    assert resolve_accelerator("auto") == "cpu" and resolve_accelerator("cpu", devices=2) == "cpu"
    with pytest.raises(BevbenchError, match="--accelerator.*no CUDA device") as exc:
        resolve_accelerator("gpu")
    assert "\n" not in str(exc.value)


def test_bad_accelerator_and_openvino_off_the_cpu_are_user_errors(tmp_path):
    with pytest.raises(BevbenchError, match="--accelerator: unknown accelerator 'tpu'"):
        resolve_accelerator("tpu")
    with pytest.raises(BevbenchError, match="--engine: --engine openvino runs on the CPU only"):
        evaluate_models([], tmp_path, "Town02", cat.make_selection(["fog"]), device="cuda", engine="openvino")
    assert isinstance(autocast("bf16-mixed", "cpu"), torch.autocast) and not isinstance(autocast("32-true", "cpu"), torch.autocast)


@pytest.mark.skipif(not NO_CUDA, reason="the machine has CUDA")
def test_cli_gpu_without_cuda_is_one_line_and_exit_2(tmp_path, capsys):
    from bevbench.cli import main

    code = main(["robustness", "--town", "Town02", "--tracking-uri", f"sqlite:///{tmp_path / 'none.db'}", "--no-log",
                 "--accelerator", "gpu"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--accelerator" in err[0] and "CUDA" in err[0], err
    assert not (tmp_path / "none.db").exists()  # refused before any sweep is looked up


# ----------------------------------------------------------------------------------------------- normalisation
def _raw(B: int = 2, H: int = 16, W: int = 28) -> dict:
    g = torch.Generator().manual_seed(0)
    return {"images": torch.randint(0, 256, (B, len(CAMS), H, W, 3), generator=g, dtype=torch.uint8),
            "bev": torch.zeros(B, 3, 4, 4, dtype=torch.uint8), "trajectory": torch.zeros(B, 1, 4, 4, dtype=torch.uint8),
            "intrinsics": torch.eye(3).expand(B, len(CAMS), 3, 3).clone(), "extrinsics": torch.eye(4).expand(B, len(CAMS), 4, 4).clone(),
            "town": ["Town02"] * B, "route": [0] * B, "frame": list(range(B)), "segment": ["straight"] * B}


def test_renormalise_is_the_other_normalisation_to_float_rounding():
    raw = _raw()
    a = finalize_batch(dict(raw), IMAGENET)["images"]  # [B,N,3,H,W]
    b = finalize_batch(dict(raw), LITE)["images"]
    assert (a - b).abs().max() > 0.5
    assert (renormalise(a, IMAGENET, LITE) - b).abs().max() < 2e-6
    assert (renormalise(b, LITE, IMAGENET) - a).abs().max() < 2e-6
    assert renormalise(a, IMAGENET, IMAGENET) is a


#: these tests need a model with ImageNet statistics beside Lite ones: the smoke preset's backbone is Lite0, so B4
B4 = {"model.backbone": "efficientnet_b4"}


def _module(name: str = "cvt") -> BevModule:
    torch.manual_seed(0)
    return BevModule(resolve("smoke", {"model.name": name, "loader.cameras": 4, **B4}).to_dict()).eval()


def test_each_model_gets_its_own_normalisation_in_its_batch():
    base = _module()
    models = [LoadedModel("a", "r", base, CAMS, 0.5, index=[0, 1, 2, 3]),
              LoadedModel("b", "r", base, CAMS[1:3], 0.5, index=[1, 2], norm=LITE),
              LoadedModel("c", "r", base, CAMS, 0.5, index=[0, 1, 2, 3], norm=LITE)]
    assert models[0].norm == IMAGENET  # from its config: efficientnet_b4, ImageNet statistics
    assert loader_normalisation(models) == LITE  # the most common one
    assert loader_normalisation(models[:1]) == IMAGENET
    raw = _raw()
    batch = finalize_batch(dict(raw), LITE)
    imgs = _per_norm(batch, models, LITE)
    assert set(imgs) == {LITE, IMAGENET} and imgs[LITE] is batch["images"]
    want = finalize_batch(dict(raw), IMAGENET)["images"]
    assert (_model_batch(batch, models[0], imgs[IMAGENET])["images"] - want).abs().max() < 2e-6
    assert torch.equal(_model_batch(batch, models[1], imgs[LITE])["images"], batch["images"][:, 1:3])


def test_a_model_with_other_statistics_scores_as_if_loaded_alone(tmp_path, one_torch_thread):
    """A Lite-normalised model beside an ImageNet one (the loader normalises for the first, the Lite model's images
    are re-normalised) gets the IoUs it gets alone (its normalisation then the loader's); its black camera is -1."""
    from bevbench.data.synthetic import write_synthetic_dataset

    cfg = resolve("smoke")
    data = write_synthetic_dataset(tmp_path / "data", [("Town02", 0)], 3, rig=cfg.rig, bev=cfg.bev)
    sel = cat.make_selection(["camera-crash", "fog"], [3], camera="front")
    kw = dict(frames=0, workers=0, fold=False, encoder_batch=0)
    lite = _module()
    mixed, rt, notes, _ = evaluate_models([LoadedModel("imagenet", "r", _module(), CAMS, 0.5),
                                           LoadedModel("lite", "r", copy.deepcopy(lite), CAMS, 0.5, norm=LITE)],
                                          data, "Town02", sel, **kw)
    alone, rt1, _, _ = evaluate_models([LoadedModel("lite", "r", copy.deepcopy(lite), CAMS, 0.5, norm=LITE)], data, "Town02", sel, **kw)
    assert any("re-normalised exactly for lite" in n for n in notes)
    assert rt["normalisations"]["lite"] == {"mean": [0.5] * 3, "std": [0.5] * 3} and rt1["normalisations"]["lite"]["std"] == [0.5] * 3
    cols = [f"iou_{c}" for c in ("road", "lane", "route")]
    a = mixed[mixed["model"] == "lite"].reset_index(drop=True)[cols].to_numpy()
    b = alone.reset_index(drop=True)[cols].to_numpy()
    assert a.shape == b.shape and np.abs(a - b).max() < 1e-4
    same_weights = mixed[mixed["model"] == "imagenet"].reset_index(drop=True)[cols].to_numpy()
    assert np.abs(a - same_weights).max() > 1e-4  # the same weights on ImageNet-normalised images score otherwise


# ----------------------------------------------------------------------------------------------- any per-image network
class PerImageNet(nn.Module):
    """A network of no registered kind with the per-image contract: ``backbone``, ``input_hw``, ``resize_images``,
    ``encode_images`` (each image on its own); the camera features averaged, then the route raster."""

    def __init__(self, bev_hw: tuple[int, int], out_channels: int = 3):
        super().__init__()
        self.image_hw, self.input_hw = (64, 112), (32, 56)
        self.backbone = nn.Sequential(nn.Conv2d(3, 8, 3, stride=2, padding=1), nn.BatchNorm2d(8), nn.ReLU())
        self.head = nn.Conv2d(9, out_channels, 1)
        self.bev_hw = bev_hw

    def resize_images(self, x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(x, size=self.input_hw, mode="bilinear", align_corners=False, antialias=True)  # [M,3,h,w]

    def encode_images(self, x: torch.Tensor) -> list[torch.Tensor]:
        return [self.backbone(self.resize_images(x))]  # [M,8,h/2,w/2]

    def forward(self, batch: dict) -> torch.Tensor:
        images = batch["images"]
        B, N = images.shape[:2]
        f = self.encode_images(images.flatten(0, 1))[0]  # [B*N,8,h',w']
        f = f.reshape(B, N, *f.shape[1:]).mean(1)  # [B,8,h',w']
        f = F.interpolate(f, size=self.bev_hw, mode="bilinear", align_corners=False)  # [B,8,h,w]
        return self.head(torch.cat([f, batch["trajectory"].to(f.dtype)], 1))  # [B,C,h,w]


def test_any_network_with_encode_images_gets_the_feature_cache(tmp_path, one_torch_thread):
    from bevbench.data.datamodule import BevDataModule
    from bevbench.data.synthetic import write_synthetic_dataset
    from bevbench.robustness.loader import collate_passes
    from bevbench.robustness.ops import apply_instance
    from bevbench.training.metrics import BevIoU

    cfg = resolve("smoke", B4)  # ImageNet statistics, as finalize_batch's default below
    data = write_synthetic_dataset(tmp_path / "data", [("Town02", 0)], 3, rig=cfg.rig, bev=cfg.bev)
    torch.manual_seed(0)
    module = BevModule(cfg.to_dict(), net=PerImageNet((cfg.bev.height, cfg.bev.width))).eval()
    sel = cat.make_selection(["camera-crash", "camera-removed"], [1], camera="front")
    rows, rt, _, n = evaluate_models([LoadedModel("per-image", "r", module, CAMS, 0.5)], data, "Town02", sel, workers=0, fold=False,
                                     encoder_batch=0)
    cache = rt["backbone_cache"]["per-image"]
    assert n == 3 and cache["misses"] == 3 * 4 + 2 and cache["hits"] > 0  # the images once, the blind and the black image
    assert "encode_images" not in module.net.__dict__  # detached afterwards
    base = BevDataModule(cfg, data).split_dataset("Town02:00")
    batch = finalize_batch(collate_passes([dict(base[i], **{"pass": 0}) for i in range(3)]))
    got = rows.set_index("corruption")
    with torch.inference_mode():  # the plain network, no cache: the same IoUs
        for inst in (cat.CLEAN, cat.BLIND, cat.Instance("camera-crash", 1, ("front",)), cat.Instance("camera-removed", 1, ("front",))):
            metric = BevIoU(0.5)
            metric.update(torch.sigmoid(module(apply_instance(batch, CAMS, inst))), batch["bev"])
            for c, v in metric.compute().items():
                assert abs(float(v) - float(got.loc[inst.corruption, c])) < 1e-6, (inst, c)


def test_no_model_name_in_the_robustness_code():
    """The robustness package names no registered model (it works on any): no cvt / unet string and no import of a
    model file; model order comes from the report's ordering function."""
    root = Path(__file__).resolve().parents[1] / "bevbench" / "robustness"
    for path in sorted(root.glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str):
                assert node.value.strip().lower() not in ("cvt", "unet", "lift"), (path.name, node.value)
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                mods = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                assert not any(m.startswith(("bevbench.models.cvt", "bevbench.models.unet", "bevbench.models.lift")) for m in mods), path.name


def test_device_keys_tell_images_apart_without_a_host_copy():
    from bevbench.robustness.cache import device_keys

    x = torch.randn(3, 3, 8, 10)
    x[2] = x[0]
    keys = device_keys(x)
    assert keys[0] == keys[2] and keys[0] != keys[1] and device_keys(x.clone()) == keys
    y = x.clone()
    y.view(-1)[5] = torch.nextafter(y.view(-1)[5], torch.tensor(10.0))  # one ulp in one pixel
    assert device_keys(y)[0] != keys[0] and device_keys(y)[1:] == keys[1:]


# ----------------------------------------------------------------------------------------------- GPU
@pytest.mark.skipif(NO_CUDA, reason="needs a CUDA device")
def test_gpu_run_gives_the_cpu_numbers(smoke_sweep, tmp_path):
    """--accelerator gpu on the smoke sweep: the CPU's IoUs to float rounding (fp32; cuDNN / TF32), bf16 close, the
    feature cache on the device, and --devices 2 when two GPUs are visible."""
    import json

    from bevbench.cli import main

    def run(name, *extra):
        argv = ["robustness", "--town", "Town02", "--tracking-uri", smoke_sweep["uri"], "--out", str(tmp_path / name),
                "--frames", "4", "--corruptions", "camera-crash", "extrinsic-yaw", "fog", "--severities", "3", "--workers", "0",
                "--no-log", *extra]
        assert main(argv) == 0
        js = json.loads((tmp_path / name / "robustness.json").read_text())
        return js, {(r["model"], r["corruption"], r["variant"]): {k: v for k, v in r.items() if k.startswith("iou_")}
                    for r in js["variants"]}

    cpu_js, cpu = run("cpu", "--accelerator", "cpu")
    gpu_js, gpu = run("gpu", "--accelerator", "gpu")
    assert gpu_js["runtime"]["accelerator"] == "gpu" and cpu_js["runtime"]["accelerator"] == "cpu"
    assert gpu_js["runtime"]["encoder_batch"] == 0  # the whole batch per encoder call on a GPU
    assert any(v["hits"] > 0 for v in gpu_js["runtime"]["backbone_cache"].values())  # the cache works on the device
    assert gpu.keys() == cpu.keys()
    diff = max(abs(gpu[k][c] - cpu[k][c]) for k in cpu for c in cpu[k] if cpu[k][c] == cpu[k][c])
    assert diff <= 0.02, diff
    bf16_js, bf16 = run("bf16", "--accelerator", "gpu", "--precision", "bf16-mixed")
    assert bf16_js["runtime"]["precision"] == "bf16-mixed"
    assert max(abs(bf16[k][c] - cpu[k][c]) for k in cpu for c in cpu[k] if cpu[k][c] == cpu[k][c]) <= 0.05
    if torch.cuda.device_count() >= 2:
        two_js, two = run("two", "--accelerator", "gpu", "--devices", "2")
        assert two_js["runtime"]["devices"] == 2 and two.keys() == gpu.keys()
        assert max(abs(two[k][c] - gpu[k][c]) for k in gpu for c in gpu[k] if gpu[k][c] == gpu[k][c]) <= 1e-3
