"""``--engine openvino``: the CVT's backbone in OpenVINO Runtime gives the features torch gives (fp32 to float
rounding, bf16 close), the feature cache wraps it unchanged and detaching restores the network, the UNet stays
in torch with a note, and on the smoke sweep the robustness numbers equal torch's; an unknown engine or a missing
OpenVINO is one line.

The checks that run OpenVINO are in ``engine_checks.py``, in child processes (its docstring says why): the unit
checks together in one, the smoke-sweep check in its own."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from bevbench.errors import BevbenchError
from bevbench.robustness.engine import check_engine

CHECKS = Path(__file__).with_name("engine_checks.py")


def _check(name: str, *args: str) -> None:
    proc = subprocess.run([sys.executable, str(CHECKS), name, *args], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"{name} failed (exit {proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"


UNIT_CHECKS = ["features:0", "features:1", "cache", "unet", "generic"]


@pytest.fixture(scope="module")
def unit_checks() -> dict:
    """The unit checks in one child process (one torch + OpenVINO start-up instead of four): spec -> "ok" or
    the check's traceback."""
    import json

    proc = subprocess.run([sys.executable, str(CHECKS), "many", *UNIT_CHECKS], capture_output=True, text=True,
                          timeout=600)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, f"the checks crashed (exit {proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    return json.loads(lines[-1][len("RESULT "):])


def _unit(results: dict, spec: str) -> None:
    assert results[spec] == "ok", f"{spec} failed:\n{results[spec]}"


@pytest.mark.parametrize("resize", ["0", "1"])
def test_openvino_encoder_gives_torch_features(resize, unit_checks):
    _unit(unit_checks, f"features:{resize}")


def test_feature_cache_wraps_the_openvino_encoder_and_detach_restores_the_net(unit_checks):
    _unit(unit_checks, "cache")


def test_unet_stays_in_torch_with_a_note(unit_checks):
    _unit(unit_checks, "unet")


def test_openvino_encoder_on_any_per_image_network(unit_checks):
    _unit(unit_checks, "generic")


def test_openvino_engine_on_the_smoke_sweep(smoke_sweep, tmp_path):
    _check("sweep", smoke_sweep["uri"], str(tmp_path))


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
    assert "openvino" not in {m.split(".")[0] for m in sys.modules if sys.modules[m] is not None}  # never loaded here
