"""Layering and size of the package's modules.

The layers themselves are pyproject.toml's import contract (``[tool.importlinter]``, checked by
``tests/test_import_contracts.py``): cli -> commands -> robustness | sweep -> report -> training | record -> data ->
render -> towns -> config -> models -> the base modules. Here: every top-level module or package of bevbench has a
layer there, two rules spelled out on the source's AST (lazy imports count too), and no module over 500 lines.
"""
import ast
import tomllib
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "bevbench"
PYPROJECT = PACKAGE.parent / "pyproject.toml"
MAX_LINES = 500


def contract_layers() -> list[list[str]]:
    """The top-level layers contract of pyproject.toml, top to bottom: each layer's module names (``a | b``)."""
    contracts = tomllib.loads(PYPROJECT.read_text())["tool"]["importlinter"]["contracts"]
    (main,) = [c for c in contracts if c["type"] == "layers" and not c.get("containers")]
    return [[m.strip() for m in layer.replace(":", "|").split("|")] for layer in main["layers"]]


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


def imports_of(source: str, module: str, target: str) -> list[str]:
    """The imports of ``module`` that reach ``target`` (``bevbench.data``) or anything inside it."""
    return [n for n in imported_modules(source, module) if n == target or n.startswith(target + ".")]


def _modules():
    for f in sorted(PACKAGE.rglob("*.py")):
        rel = f.relative_to(PACKAGE.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if len(parts) > 1:
            yield f, ".".join(parts)


def test_every_top_level_module_has_a_layer():
    placed = [m for layer in contract_layers() for m in layer]
    assert len(placed) == len(set(placed)), placed
    top = {f"bevbench.{m.split('.')[1]}" for _, m in _modules()}
    assert not top - set(placed), f"add {sorted(top - set(placed))} to the layers of pyproject.toml's [tool.importlinter]"
    assert not set(placed) - top, f"pyproject.toml's layers name modules that do not exist: {sorted(set(placed) - top)}"


def test_config_sits_above_models():
    # config builds the models' config sections (it may import bevbench.models); models take duck-typed objects
    order = [i for i, layer in enumerate(contract_layers()) for m in layer if m in ("bevbench.config", "bevbench.models")]
    assert len(order) == 2 and order[0] < order[1]


@pytest.mark.parametrize("below,above", [(("render", "towns"), "bevbench.data"), (("models",), "bevbench.config")])
def test_lower_packages_never_import_these(below, above):
    """Nothing under bevbench/render or bevbench/towns imports bevbench.data; nothing under bevbench/models
    imports bevbench.config (TYPE_CHECKING imports included)."""
    files = [(f, m) for f, m in _modules() if m.split(".")[1] in below]
    assert len(files) >= 3
    bad = {m: imports_of(f.read_text(), m, above) for f, m in files}
    assert not {m: b for m, b in bad.items() if b}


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
    assert imports_of(source, "bevbench.render.sky", "bevbench.data"), source


def test_the_check_allows_lower_layers():
    src = "from bevbench.towns.town import Town\nfrom bevbench.geometry import BevGrid\nfrom . import materials\n"
    assert imported_modules(src, "bevbench.render.sky")[-1] == "bevbench.render.materials"
    assert not imports_of(src, "bevbench.render.sky", "bevbench.data")
    assert not imports_of("from bevbench.database import x", "bevbench.render.sky", "bevbench.data")


def test_no_module_is_over_500_lines():
    sizes = {str(f.relative_to(PACKAGE.parent)): len(f.read_text().splitlines()) for f in PACKAGE.rglob("*.py")}
    assert len(sizes) > 50
    over = {f: n for f, n in sorted(sizes.items()) if n > MAX_LINES}
    assert not over, f"split these by idea (at most {MAX_LINES} lines per module): {over}"
