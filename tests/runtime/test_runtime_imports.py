"""The production node loads neither the plant, nor plotting, nor the CLI or the HIL harness.

Checked in a fresh interpreter (this one has imported everything the other tests use):
``import prex_ctrl.runtime.node`` and then the names in ``sys.modules``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
#: Module prefixes the production loop must not load (a module or any of its submodules).
FORBIDDEN = ("hil_sim", "matplotlib", "prex_ctrl.cli", "prex_ctrl.hil")


def loaded_modules(statement: str) -> list[str]:
    """``sys.modules`` of a fresh interpreter (this worktree first on the path) after ``statement``."""
    code = f"import json, sys\n{statement}\nprint(json.dumps(sorted(sys.modules)))"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def forbidden(modules: list[str]) -> list[str]:
    return [m for m in modules if any(m == p or m.startswith(p + ".") for p in FORBIDDEN)]


@pytest.mark.parametrize("module", ["prex_ctrl.runtime.node", "prex_ctrl.runtime.assembly",
                                    "prex_ctrl.runtime.status"])
def test_the_runtime_layer_loads_no_plant_plotting_cli_or_harness(module):
    modules = loaded_modules(f"import {module}")
    assert module in modules
    assert forbidden(modules) == []


def test_the_check_sees_a_forbidden_import():
    """The same check on a statement that does load the harness (and so the plant) fails."""
    modules = loaded_modules("import prex_ctrl.runtime.node, prex_ctrl.hil.in_process")
    found = forbidden(modules)
    assert "prex_ctrl.hil.in_process" in found and any(m.startswith("hil_sim") for m in found)
