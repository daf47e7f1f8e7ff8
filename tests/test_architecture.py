"""The package's structure, checked from its source: layers, private names, settings, lazy start-up.

These read the code (``ast``), so a change that breaks a rule of docs/architecture.md fails here.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "jlaw_gtsam"

#: layer -> the layers it may import (besides itself); mirrors the table in docs/architecture.md
ALLOWED = {
    "core": set(),
    "factors": {"core"},
    "linear": {"core", "factors"},
    "solvers": {"core", "factors", "linear"},
    "slam": {"core", "factors", "linear", "solvers"},
    "models": {"core"},
    "data": {"core", "models"},
    "training": {"core", "data", "models"},
    "eval": {"core"},
    "root": {"core", "factors", "linear", "solvers"},
    "pipelines": {"core", "factors", "linear", "solvers", "slam", "models", "data", "training", "eval"},
    "experiments": {"core", "factors", "linear", "solvers", "slam", "models", "data", "training", "eval", "pipelines"},
    "bench": {"core", "factors", "linear", "solvers", "models", "data", "training", "eval"},
    "commands": {
        "core",
        "factors",
        "linear",
        "solvers",
        "slam",
        "models",
        "data",
        "training",
        "eval",
        "pipelines",
        "experiments",
        "bench",
        "commands",
    },
    "cli": {"core", "commands"},
    "assets": set(),
}


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    name = ".".join(rel.parts)
    return name[: -len(".__init__")] if name.endswith(".__init__") else name


def layer_of(module: str) -> str:
    parts = module.split(".")
    return "root" if len(parts) == 1 else parts[1]


def sources():
    return sorted(PACKAGE.rglob("*.py"))


def jlaw_imports(tree: ast.AST):
    """(module, names) of every jlaw_gtsam import in a module, at any depth."""
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "jlaw_gtsam":
            yield node.module, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "jlaw_gtsam":
                    yield a.name, []


def test_layers_import_only_the_layers_below_them():
    bad = []
    for path in sources():
        src = layer_of(module_name(path))
        assert src in ALLOWED, f"{path}: layer {src!r} is not in the layer table"
        for module, names in jlaw_imports(ast.parse(path.read_text())):
            targets = (
                {layer_of(module)}
                if module != "jlaw_gtsam"
                else {layer_of(f"jlaw_gtsam.{n}") if (PACKAGE / n).is_dir() else "root" for n in names}
            )
            for dst in targets - {src}:
                if dst not in ALLOWED[src]:
                    bad.append(f"{module_name(path)} ({src}) imports {module} ({dst})")
    assert not bad, "layering violations:\n" + "\n".join(bad)


def test_the_core_never_imports_pipelines_data_or_entry_points():
    core = {"root", "core", "factors", "linear", "solvers"}
    forbidden = {"pipelines", "experiments", "data", "commands", "cli"}
    assert all(not (ALLOWED[layer] & forbidden) for layer in core)


def test_no_module_imports_a_private_name_of_another():
    bad = []
    for path in sources():
        me = module_name(path)
        for module, names in jlaw_imports(ast.parse(path.read_text())):
            if module != me:
                bad += [f"{me} imports {module}.{n}" for n in names if n.startswith("_") and not n.startswith("__")]
            if any(part.startswith("_") and not part.startswith("__") for part in module.split(".")):
                bad.append(f"{me} imports the private module {module}")
    assert not bad, "\n".join(bad)


def test_only_the_settings_module_reads_the_environment():
    bad = []
    for path in sources():
        if module_name(path) == "jlaw_gtsam.core.settings":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if (
                isinstance(node, ast.Attribute)
                and node.attr in ("environ", "getenv", "environb")
                and isinstance(node.value, ast.Name)
                and node.value.id == "os"
            ):
                bad.append(f"{module_name(path)}:{node.lineno} reads os.{node.attr}")
            if (
                isinstance(node, ast.ImportFrom)
                and node.module == "os"
                and {a.name for a in node.names} & {"environ", "getenv"}
            ):
                bad.append(f"{module_name(path)}:{node.lineno} imports the environment from os")
    assert not bad, "\n".join(bad)


def test_no_test_hooks_in_library_code():
    bad = [f"{module_name(p)}" for p in sources() if "_fail_after" in p.read_text() or '"fail"' in p.read_text()]
    assert not bad


@pytest.mark.parametrize("argv", [["--help"], ["smooth", "--help"], ["experiment", "--help"]])
def test_help_imports_neither_torch_nor_gtsam(argv):
    code = (
        "import sys\nfrom jlaw_gtsam.cli import main\n"
        f"try:\n    main({argv!r})\nexcept SystemExit:\n    pass\n"
        "heavy = [m for m in ('torch', 'gtsam', 'h5py', 'matplotlib') if m in sys.modules]\n"
        "print('HEAVY', heavy)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "HEAVY []" in out.stdout, out.stdout[-2000:] + out.stderr[-2000:]


def test_public_api_resolves_lazily_and_completely():
    code = (
        "import sys, jlaw_gtsam as jl\nassert 'torch' not in sys.modules and 'gtsam' not in sys.modules\n"
        "missing = [n for n in jl.__all__ if getattr(jl, n, None) is None]\nprint('MISSING', missing)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "MISSING []" in out.stdout, out.stdout[-2000:] + out.stderr[-2000:]
