"""The import contract of pyproject.toml (``[tool.importlinter]``): ``lint-imports`` keeps every contract, and a
change that adds an import running back up a layer, or a cycle inside a package, fails with the import named."""
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: The venv's lint-imports (installed by the dev extra next to the interpreter running the tests).
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def lint_imports(root: Path) -> subprocess.CompletedProcess:
    """``lint-imports`` on the package under ``root`` with ``root``'s pyproject.toml (no cache files written)."""
    return subprocess.run([str(LINT_IMPORTS), "--no-cache", "--no-logo", str(root / "pyproject.toml")], cwd=root,
                          env={"PATH": str(LINT_IMPORTS.parent), "PYTHONPATH": str(root)},
                          capture_output=True, text=True, timeout=120)


def test_every_contract_is_kept():
    assert LINT_IMPORTS.is_file(), f"{LINT_IMPORTS} missing: install the dev extra (pip install -e '.[dev]')"
    proc = lint_imports(ROOT)
    assert proc.returncode == 0, "an import breaks pyproject.toml's [tool.importlinter] contracts:\n" + proc.stdout[-6000:] + proc.stderr[-2000:]
    assert "0 broken" in proc.stdout


def test_an_upward_import_and_a_cycle_fail_naming_the_import(tmp_path):
    """A copy of the package with two bad imports: towns (low) importing data (above it), lazily inside a
    function, and record/job.py importing the recorder that imports it."""
    shutil.copytree(ROOT / "bevbench", tmp_path / "bevbench", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    town = tmp_path / "bevbench" / "towns" / "town.py"
    town.write_text(town.read_text() + "\n\ndef _bad():\n    from bevbench.data import format  # noqa: F401\n")
    job = tmp_path / "bevbench" / "record" / "job.py"
    job.write_text(job.read_text() + "\nfrom bevbench.record import recorder  # noqa: E402, F401\n")
    proc = lint_imports(tmp_path)
    assert proc.returncode != 0, proc.stdout[-3000:]
    out = proc.stdout
    assert "bevbench.towns.town -> bevbench.data.format" in out, out[-3000:]
    cycle = out[out.index("No cycles are allowed in bevbench.record"):] if "No cycles are allowed in bevbench.record" in out else ""
    assert ".job -> .recorder" in cycle or ".recorder -> .job" in cycle, out[-3000:]  # the import to remove, either side
