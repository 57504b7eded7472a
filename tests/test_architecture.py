"""The layering of ``docs/conventions.md``, checked on the source: who may import whom.

- ``drivers`` (wire codecs, RTC client, actuator backends, files) imports nothing of the
  controller or of the plant: it is the part both of them use.
- The controller core (``prex_ctrl`` but its ``cli``, ``hil`` and ``reporting`` wiring)
  imports neither the plant nor matplotlib; apart from ``prex_ctrl.runtime`` (the node on
  the real links) it imports no ``drivers``, zmq or python-can either; and the runtime
  loads neither the plant, nor matplotlib, nor the command line.
- ``hil_sim`` (the plant) may read the controller's configuration, nothing else of it.
- ``prex_ctrl.monitor`` (the live page) meets the controller only through its status stream:
  it imports neither the runtime nor the controller's core, nor the plant; and nothing but
  the command line imports it or the web library (bokeh).

Imports are read from the syntax tree, function-level ones included (a lazy import is still
a dependency), relative ones resolved; ``importlib.import_module("...")`` with a literal
name counts too. One check imports the runtime node in a fresh interpreter and looks at
what it loaded, which also catches an import made by a package's ``__init__``.
"""

import ast
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Violations of the current tree that other changes are removing; each is checked (a fixed
# one passes, strict=False) and nothing else is excused. Empty these sets once they pass.
KNOWN_CORE_PLANT: set[str] = set()
KNOWN_CORE_DRIVERS: set[str] = set()
KNOWN_RUNTIME: set[str] = set()
KNOWN_DRIVERS: set[str] = set()
KNOWN_PLANT: set[str] = set()
KNOWN_WORDING: set[str] = set()
KNOWN_RUNTIME_LOADS = False


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(path: Path) -> set[str]:
    """Every module ``path`` imports, dotted; ``from a import b`` gives ``a.b`` (b may be a name).

    ``from a import b`` is not taken as an import of ``a`` alone (it runs ``a/__init__``,
    which the same checks read): ``from prex_ctrl import config`` is the configuration.
    """
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module_name(path).split(".")
    if path.name != "__init__.py":
        package.pop()
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            names |= {module if alias.name == "*" else f"{module}.{alias.name}" for alias in node.names}
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and ((isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
                   or (isinstance(node.func, ast.Name) and node.func.id in ("import_module", "__import__")))):
            names.add(node.args[0].value)
    return names


def within(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def offending(path: Path, forbidden: tuple[str, ...]) -> list[str]:
    return sorted(n for n in imported_modules(path) if within(n, forbidden))


def modules(package: str, exclude: tuple[str, ...] = (), only: tuple[str, ...] = ()) -> list[Path]:
    """The package's modules, without the subpackages ``exclude``, or only those in ``only``."""
    out = []
    for p in sorted((ROOT / package).rglob("*.py")):
        first = p.relative_to(ROOT / package).parts[0].removesuffix(".py")
        if first in exclude or (only and first not in only):
            continue
        out.append(p)
    return out


def cases(paths: list[Path], known: set[str]) -> list:
    """One case per module; those in ``known`` may fail (strict=False) for now."""
    reason = "a layering fix made in parallel; remove from the KNOWN set once merged"
    return [pytest.param(p, id=str(p.relative_to(ROOT)),
                         marks=[pytest.mark.xfail(strict=False, reason=reason)]
                         if str(p.relative_to(ROOT)) in known else [])
            for p in paths]


WIRING = ("cli", "hil", "reporting", "monitor")
PLANT_AND_PLOTS = ("hil_sim", "matplotlib")
LINKS = ("drivers", "zmq", "can")


@pytest.mark.parametrize("path", cases(modules("prex_ctrl", exclude=WIRING), KNOWN_CORE_PLANT))
def test_controller_core_imports_neither_the_plant_nor_matplotlib(path):
    assert not offending(path, PLANT_AND_PLOTS), path


@pytest.mark.parametrize("path", cases(modules("prex_ctrl", exclude=(*WIRING, "runtime")), KNOWN_CORE_DRIVERS))
def test_controller_core_imports_neither_drivers_nor_the_transports(path):
    assert not offending(path, LINKS), path


@pytest.mark.parametrize("path", cases(modules("prex_ctrl", only=("runtime",)), KNOWN_RUNTIME))
def test_runtime_imports_neither_the_plant_nor_matplotlib_nor_the_wiring(path):
    assert not offending(path, (*PLANT_AND_PLOTS, "prex_ctrl.cli", "prex_ctrl.hil", "prex_ctrl.monitor", "bokeh")), path


@pytest.mark.parametrize("path", cases(modules("prex_ctrl", only=("monitor",)), set()))
def test_the_monitor_reads_only_the_status_stream(path):
    core = ("prex_ctrl.runtime", "prex_ctrl.estimation", "prex_ctrl.control", "prex_ctrl.design", "prex_ctrl.hil",
            "prex_ctrl.reporting", "prex_ctrl.cli", "hil_sim", "matplotlib")
    assert not offending(path, core), path


@pytest.mark.parametrize("path", cases([p for p in modules("prex_ctrl", exclude=("cli", "monitor"))]
                                       + modules("drivers") + modules("hil_sim"), set()))
def test_only_the_command_line_imports_the_monitor_or_bokeh(path):
    assert not offending(path, ("prex_ctrl.monitor", "bokeh")), path


@pytest.mark.parametrize("path", cases(modules("drivers"), KNOWN_DRIVERS))
def test_drivers_import_neither_the_controller_nor_the_plant(path):
    assert not offending(path, ("prex_ctrl", "hil_sim")), path


@pytest.mark.parametrize("path", cases(modules("hil_sim"), KNOWN_PLANT))
def test_the_plant_reads_only_the_controller_s_configuration(path):
    assert [n for n in offending(path, ("prex_ctrl",))
            if not within(n, ("prex_ctrl.config", "prex_ctrl.child_processes"))] == [], path


@pytest.mark.xfail(KNOWN_RUNTIME_LOADS, strict=False, reason="a layering fix made in parallel")
def test_importing_the_runtime_node_loads_neither_the_plant_nor_plots_nor_the_wiring():
    code = "import json, sys; import prex_ctrl.runtime.node; print(json.dumps(sorted(sys.modules)))"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=300, check=True).stdout
    loaded = json.loads(out.splitlines()[-1])
    assert "prex_ctrl.runtime.node" in loaded
    assert [m for m in loaded if within(m, ("hil_sim", "matplotlib", "prex_ctrl.cli", "prex_ctrl.hil",
                                            "prex_ctrl.monitor", "bokeh"))] == []


WORDING = re.compile(r"DESIGN\.md|\b(?:issue|stop)\s*#?\s*\d+", re.IGNORECASE)


@pytest.mark.parametrize("path", cases([p for package in ("prex_ctrl", "drivers", "hil_sim", "benchmarks")
                                        for p in sorted((ROOT / package).rglob("*.py"))], KNOWN_WORDING))
def test_the_code_cites_no_design_notes_and_no_work_items(path):
    """The conventions live in docs/conventions.md; a module says what and why, not its history."""
    hits = [m.group(0) for m in WORDING.finditer(path.read_text(encoding="utf-8"))]
    assert not hits, (path, hits)


def test_nothing_reads_the_shared_reference_folder():
    for package in ("prex_ctrl", "drivers", "hil_sim", "tests", "benchmarks"):
        for path in (ROOT / package).rglob("*.py"):
            if path.name == "test_architecture.py":
                continue
            assert "../shared" not in path.read_text(encoding="utf-8"), path
