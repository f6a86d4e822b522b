"""The layers of docs/architecture.md, checked over every module's imports (with ``ast``, nothing is imported).

Every ``import`` and ``from ... import`` counts, at module level or inside a function (a lazy import is
still a dependency), and so does ``importlib.import_module("...")`` with a literal name. A module
belongs to the longest unit of ``ALLOWED`` its name starts with; it may import its own unit and the
units listed for it, nothing else of the project.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]

CORE = {"core", "config"}
PRODUCT = {"flightmodel", "service"}
STAND_INS = {"sim_bridge"}
APPLICATIONS = {"activemocap"}
PACKAGES = CORE | PRODUCT | STAND_INS | {"perception"} | APPLICATIONS

# unit -> the other units it may import (docs/architecture.md "What each layer may import").
ALLOWED: dict[str, set[str]] = {
    "config": set(),
    "core": {"config"},
    # The product, in one direction: flightmodel and the fusion at the bottom, the daemon on top.
    "flightmodel": CORE,
    "service": CORE,  # service/__init__.py
    "service.threads": CORE,
    "service.fusion": CORE,
    "service.recording": CORE,
    "service.planning": CORE | {"service.fusion"},
    "service.daemon": CORE | {"flightmodel", "service.threads", "service.fusion", "service.planning",
                              "service.recording"},
    # The stand-ins for the world, and the detector: the core only.
    "sim_bridge": CORE,
    "perception": CORE,
    # The applications compose everything.
    "activemocap": PACKAGES | {"service.threads", "service.fusion", "service.recording", "service.planning",
                               "service.daemon"},
}


def module_name(path: Path, root: Path = REPO_ROOT) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def unit_of(name: str) -> str | None:
    """The longest unit of ALLOWED that ``name`` is or lies in; None outside the project."""
    best = None
    for unit in ALLOWED:
        if (name == unit or name.startswith(unit + ".")) and (best is None or len(unit) > len(best)):
            best = unit
    return best


def imported_names(path: Path, root: Path = REPO_ROOT) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in the file, relative ones resolved."""
    module = module_name(path, root)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            # ``from service import fusion`` imports service.fusion: each imported name counts as ``module.name``
            # (a function or class name lies in its module's unit anyway).
            out += [(node.lineno, name if alias.name == "*" else f"{name}.{alias.name}") for alias in node.names]
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            out.append((node.lineno, node.args[0].value))
    return out


def project_modules() -> list[Path]:
    return sorted(p for pkg in sorted(PACKAGES) for p in (REPO_ROOT / pkg).rglob("*.py") if "__pycache__" not in p.parts)


def layer_violations(paths, root: Path = REPO_ROOT) -> list[str]:
    problems = []
    for path in paths:
        own = unit_of(module_name(path, root))
        assert own is not None, f"{path}: a module outside every unit of ALLOWED (add its package there)"
        seen = set()
        for line, name in imported_names(path, root):
            target = unit_of(name)
            if target is None or target == own or target in ALLOWED[own] or (line, target) in seen:
                continue
            seen.add((line, target))
            problems.append(f"{path.relative_to(root)}:{line}: {module_name(path, root)} ({own}) imports {name} ({target}); "
                            f"{own} may import only {sorted(ALLOWED[own]) or 'nothing of the project'}")
    return problems


def test_every_package_is_in_a_layer():
    on_disk = {p.name for p in REPO_ROOT.iterdir() if (p / "__init__.py").is_file()} - {"tests"}
    assert on_disk <= PACKAGES, f"packages in no layer of docs/architecture.md: {sorted(on_disk - PACKAGES)}"


def test_imports_follow_the_layers():
    paths = project_modules()
    assert len(paths) > 100  # the walk found the project
    problems = layer_violations(paths)
    assert not problems, "imports against docs/architecture.md:\n" + "\n".join(problems)


@pytest.mark.parametrize("unit, source, bad", [
    ("service/daemon/x.py", "from sim_bridge.world import load_clip\n", "sim_bridge"),
    ("service/fusion/x.py", "def f():\n    import perception.detector\n", "perception"),
    ("service/x.py", "from activemocap.cli import CliError\n", "activemocap"),
    ("flightmodel/x.py", "from service.camera import look_at\n", "service"),
    ("sim_bridge/x.py", "from service.fusion.fuser import PoseFuser\n", "service.fusion"),
    ("sim_bridge/x.py", "from service import planning\n", "service.planning"),
    ("perception/x.py", "import importlib\nimportlib.import_module('service.daemon.app')\n", "service.daemon"),
    ("service/planning/x.py", "from ..daemon import app\n", "service.daemon"),
    ("core/x.py", "from service.threads import limit_numeric_threads\n", "service.threads"),
])
def test_a_wrong_import_is_named(tmp_path, unit, source, bad):
    """The check fails on each kind of arrow the layers forbid, naming the module and what it imports."""
    path = tmp_path / unit
    path.parent.mkdir(parents=True)
    path.write_text(source)
    problems = layer_violations([path], tmp_path)
    assert len(problems) == 1 and f"({bad})" in problems[0] and unit in problems[0], problems


def test_the_applications_may_compose_everything(tmp_path):
    path = tmp_path / "activemocap" / "x.py"
    path.parent.mkdir(parents=True)
    path.write_text("from sim_bridge.world import World\nfrom service.daemon.app import Daemon\nimport perception\n")
    assert layer_violations([path], tmp_path) == []
