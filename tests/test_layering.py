"""Layering: lower layers never import higher ones (read from the source's AST, so lazy imports count too).

geometry / io / calibration / errors / config -> towns -> render -> data, record -> models, training
-> sweep, report, robustness -> commands, cli; a top-level ``<layer>_<part>.py`` belongs to ``<layer>``.
In particular nothing under ``bevbench/render`` or ``bevbench/towns`` imports ``bevbench.data``.
"""
import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "bevbench"

#: rank of each top-level module / sub-package of bevbench; a module may import only ranks <= its own
LAYERS = {
    "errors": 0, "io": 0, "calibration": 0, "geometry": 0, "config": 0, "console": 0, "proctree": 0,
    "towns": 1,
    "render": 2,
    "data": 3, "record": 3,
    "models": 4, "training": 4,
    "sweep": 5, "report": 5, "robustness": 5,
    "commands": 6, "cli": 6,
}


def layer_of(name: str) -> int | None:
    """Rank of the top-level bevbench module or package ``name``; ``<layer>_<part>`` modules (``sweep_plan``)
    are part of ``<layer>``. None when unplaced."""
    return LAYERS.get(name, LAYERS.get(name.split("_")[0]))


def imported_modules(source: str, module: str) -> list[str]:
    """Absolute names of every module ``source`` (the text of module ``module``, e.g. ``bevbench.render.sky``)
    imports anywhere (top level or inside functions), relative imports resolved."""
    out = []
    package = module.split(".")[:-1]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            name = ".".join(base + ([node.module] if node.module else []))
            # ``from bevbench import data`` imports the sub-package bevbench.data
            out += [f"{name}.{a.name}" for a in node.names] if not node.module or name == "bevbench" else [name]
    return out


def layer_violations(source: str, module: str) -> list[str]:
    """The imports of ``module`` that reach a higher layer than its own."""
    own = layer_of(module.split(".")[1])
    bad = []
    for name in imported_modules(source, module):
        parts = name.split(".")
        if parts[0] == "bevbench" and len(parts) > 1 and (layer_of(parts[1]) or 0) > own:
            bad.append(name)
    return bad


def _modules():
    for f in sorted(PACKAGE.rglob("*.py")):
        rel = f.relative_to(PACKAGE.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if len(parts) > 1:
            yield f, ".".join(parts)


def test_every_package_module_has_a_layer():
    unplaced = {m.split(".")[1] for _, m in _modules() if layer_of(m.split(".")[1]) is None}
    assert not unplaced, f"add {sorted(unplaced)} to LAYERS in tests/test_layering.py (and to DESIGN.md's layering)"


def test_render_and_towns_never_import_data():
    files = [(f, m) for f, m in _modules() if m.split(".")[1] in ("render", "towns")]
    assert len(files) >= 10
    bad = {m: [n for n in imported_modules(f.read_text(), m) if n == "bevbench.data" or n.startswith("bevbench.data.")]
           for f, m in files}
    assert not {m: b for m, b in bad.items() if b}


def test_no_module_imports_a_higher_layer():
    bad = {m: layer_violations(f.read_text(), m) for f, m in _modules()}
    assert not {m: b for m, b in bad.items() if b}


def test_parts_of_a_layer_share_its_rank():
    assert layer_of("sweep_plan") == LAYERS["sweep"] and layer_of("render") == LAYERS["render"] and layer_of("zzz") is None
    assert layer_violations("from bevbench.sweep_plan import x", "bevbench.training.run")


@pytest.mark.parametrize("source", [
    "from bevbench.data.format import atomic_write_text",
    "import bevbench.data.format as fmt",
    "def f():\n    from bevbench.data import format as fmt\n",
    "from bevbench import data",
    "from ..data import format",
    "from .. import data",
])
def test_the_check_sees_every_form_of_import(source):
    # a render module importing the data layer, in every spelling, is caught
    assert layer_violations(source, "bevbench.render.sky"), source


def test_the_check_allows_lower_layers():
    src = "from bevbench.towns.town import Town\nfrom bevbench.geometry import BevGrid\nfrom . import materials\n"
    assert imported_modules(src, "bevbench.render.sky")[-1] == "bevbench.render.materials"
    assert not layer_violations(src, "bevbench.render.sky")
