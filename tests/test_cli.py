"""The console script: every subcommand is listed with help, user errors are one line + exit 2, flags map to config."""
import subprocess
import sys

import pytest

from bevbench.cli import build_parser, main
from bevbench.config import resolve
from bevbench.data.cli_args import loader_overrides

COMMANDS = ("check-data", "demo", "evaluate", "generate", "models", "record", "report", "show-sample", "sweep", "town", "train",
            "ui", "weights")


def test_help_lists_every_subcommand(capsys):
    # the console entry point once in a fresh interpreter, then each subcommand's help in this one (a subprocess
    # per subcommand cost 30 s of imports for the same parsers)
    out = subprocess.run([sys.executable, "-m", "bevbench.cli", "--help"], capture_output=True, text=True, check=True).stdout
    for name in COMMANDS:
        assert name in out, name
    for name in COMMANDS:
        with pytest.raises(SystemExit) as exc:
            main([name, "--help"])
        assert exc.value.code == 0 and "usage:" in capsys.readouterr().out, name


def test_unknown_preset_is_one_line_exit_2(tmp_path, capsys):
    (tmp_path / "dataset.json").write_text("{}")
    assert main(["train", "--preset", "nope", "--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown preset 'nope'" in err[0] and "paper" in err[0]


@pytest.mark.parametrize("command", ["train", "sweep"])
def test_loader_flags_reach_the_config(command):
    args = build_parser().parse_args([command, "--data", "d", "--resample", "segment", "--skip-bad", "--camera-names", "front,rear"])
    cfg = resolve("smoke", loader_overrides(args))
    assert cfg.loader.resample == "segment" and cfg.loader.skip_bad is True
    assert cfg.loader.camera_names == ["front", "rear"]


def test_quiet_console_silences_library_noise_only():
    """The known noise is dropped where it arises; real warnings and every warning of our own code still show;
    --verbose (verbose=True) shows everything; logger levels are restored afterwards."""
    import logging
    import warnings

    from bevbench.console import quiet_console

    def shown() -> list[str]:
        cases = [  # (message, category, module the warning is attributed to)
            ("Checkpoint directory /runs/x exists and is not empty.", UserWarning, "lightning.pytorch.callbacks.model_checkpoint"),
            ("`isinstance(treespec, LeafSpec)` is deprecated", FutureWarning, "lightning.pytorch.utilities._pytree"),
            ("starlette.middleware.wsgi is deprecated", DeprecationWarning, "mlflow.server.fastapi_app"),
            ("our own deprecation", DeprecationWarning, "bevbench.data.dataset"),
            ("our own future change", FutureWarning, "bevbench.training.run"),
            ("The number of training batches (4) is smaller than the logging interval", UserWarning, "lightning.pytorch.loops.fit_loop"),
        ]
        with warnings.catch_warnings(record=True) as rec:
            for msg, cat, module in cases:
                warnings.warn_explicit(msg, cat, f"{module.replace('.', '/')}.py", 1, module=module)
        return [str(w.message) for w in rec]

    rank_zero = logging.getLogger("lightning.pytorch.utilities.rank_zero")  # Lightning's tips and INFO lines
    before = {n: logging.getLogger(n).level for n in ("lightning.pytorch", "mlflow")}
    with quiet_console():
        assert shown() == ["our own deprecation", "our own future change",
                           "The number of training batches (4) is smaller than the logging interval"]
        assert not rank_zero.isEnabledFor(logging.INFO) and rank_zero.isEnabledFor(logging.WARNING)
        assert not logging.getLogger("mlflow.store.db.utils").isEnabledFor(logging.INFO)
        assert logging.getLogger("bevbench.data.dataset").isEnabledFor(logging.WARNING)
    assert {n: logging.getLogger(n).level for n in before} == before
    with quiet_console(verbose=True):
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            assert len(shown()) == 6
        assert rank_zero.isEnabledFor(logging.INFO)


@pytest.mark.parametrize("command", ["train", "sweep", "evaluate", "demo"])
def test_long_commands_take_verbose(command):
    args = ["--run", "r", "--town", "T", "--data", "d"] if command == "evaluate" else ([] if command == "demo" else ["--data", "d"])
    assert build_parser().parse_args([command, *args, "--verbose"]).verbose is True
    assert build_parser().parse_args([command, *args]).verbose is False


def test_models_lists_the_registry_with_each_models_section():
    from bevbench.models import registry

    out = subprocess.run([sys.executable, "-m", "bevbench.cli", "models", "--preset", "smoke"], capture_output=True, text=True,
                         check=True).stdout
    for name in registry.names():
        assert f"\n  {name}: " in out and f"model.{name}." in out, name
    assert "model.cvt.dim = 32" in out  # the smoke preset's value, not the default 128
