"""Mixed precision: ``--precision`` reaches Lightning's Trainer (train and sweep), bf16-mixed trains on CPU."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from bevbench.cli import main
from bevbench.config import resolve
from bevbench.data.synthetic import write_synthetic_dataset


class Reached(Exception):
    """Raised by the stand-ins once they have seen what was passed."""


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("precision") / "data"
    return write_synthetic_dataset(root, [("Town01", 0), ("Town01", 1), ("Town01", 2), ("Town02", 0)], 4,
                                   bev=resolve("smoke").bev)


def test_bf16_mixed_trains_the_smoke_preset_on_cpu(data, tmp_path, monkeypatch, one_torch_thread):
    from mlflow import MlflowClient

    from bevbench.training.module import BevModule
    from bevbench.training.run import train

    seen = []
    step = BevModule.training_step

    def spy(self, batch, batch_idx):  # what the step runs under: Lightning's autocast context
        seen.append((torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu"), self.trainer.precision))
        return step(self, batch, batch_idx)

    monkeypatch.setattr(BevModule, "training_step", spy)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cfg = resolve("smoke", {"train.precision": "bf16-mixed", "train.accelerator": "cpu", "train.devices": "1",
                            "train.tracking_uri": uri, "train.runs_dir": str(tmp_path / "runs"),
                            "train.log_images": False, "loader.train": "Town01:01-02"})
    res = train(cfg, data)
    assert res["steps"] == 2 and seen == [(True, torch.bfloat16, "bf16-mixed")] * 2
    run = MlflowClient(uri).get_run(res["run_id"])
    assert run.info.status == "FINISHED" and run.data.params["train.precision"] == "bf16-mixed"
    assert 0 <= res["metrics"]["val/iou_road"] <= 1 and res["metrics"]["val/loss"] == res["metrics"]["val/loss"]  # not NaN
    state = torch.load(res["last_checkpoint"], map_location="cpu", weights_only=True)["state_dict"]
    assert {v.dtype for v in state.values() if v.is_floating_point()} == {torch.float32}  # fp32 master weights


@pytest.mark.parametrize("precision", ["bf16-mixed", "16-mixed"])
def test_train_flag_reaches_the_trainer(precision, data, tmp_path, monkeypatch):
    import lightning

    got = {}

    def trainer(**kwargs):
        got.update(kwargs)
        raise Reached

    monkeypatch.setattr(lightning, "Trainer", trainer)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(Reached):  # 16-mixed is a GPU setting: accelerator gpu (never started here)
        main(["train", "--preset", "smoke", "--data", str(data), "--precision", precision, "--accelerator", "gpu",
              "--tracking-uri", f"sqlite:///{tmp_path / 'mlflow.db'}", "--set", "train.log_images=false"])
    assert got["precision"] == precision and got["accelerator"] == "gpu"


def test_sweep_flag_reaches_every_child(data, tmp_path, monkeypatch):
    import bevbench.sweep.runner as sweep

    got = []

    def fake_train(cfg, data_dir, **kw):
        got.append(cfg.train.precision)
        raise Reached

    monkeypatch.setattr(sweep, "_default_fns", lambda: (fake_train, None))
    monkeypatch.setattr("bevbench.sweep.tracking.PARENT_SETTLE_S", 0.0)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(Reached):
        main(["sweep", "--preset", "smoke", "--data", str(data), "--only", "unet-l1-4cam", "--precision", "16-mixed",
              "--tracking-uri", f"sqlite:///{tmp_path / 'mlflow.db'}"])
    assert got == ["16-mixed"]


def test_precision_errors_are_one_line(data, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    base = ["train", "--preset", "smoke", "--data", str(data), "--tracking-uri", f"sqlite:///{tmp_path / 'm.db'}"]
    assert main([*base, "--precision", "16-mixed", "--accelerator", "cpu"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "train.precision" in err and "bf16-mixed" in err
    assert main([*base, "--precision", "fp8"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown precision 'fp8'; valid: 32-true, bf16-mixed, 16-mixed" in err
