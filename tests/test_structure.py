"""The layering rules: who may import whom, and what a role process loads."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# package -> the project packages it may import (protocol and common at the bottom, deploy on top)
ALLOWED = {
    "protocol": set(),
    "common": set(),
    "simulator": {"protocol", "common"},
    "agents": {"protocol", "common"},
    "critic": {"protocol", "common"},
}
PROJECT = {"protocol", "common", "simulator", "agents", "critic", "deploy"}


def imported_packages(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names & PROJECT


def test_imports_run_one_way() -> None:
    for package, allowed in ALLOWED.items():
        for path in sorted((ROOT / package).glob("*.py")):
            wrong = imported_packages(path) - allowed - {package}
            assert not wrong, f"{path.relative_to(ROOT)} imports {sorted(wrong)}"


def test_role_processes_load_no_trainer_code_and_no_gymnasium() -> None:
    code = ("import sys, deploy.cli.agent, deploy.cli.critic; "
            "print(sorted(m for m in sys.modules if m in ('gymnasium', 'pettingzoo', 'deploy.serial.trainer', "
            "'deploy.serial.env_adapter')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_the_simulator_process_loads_no_torch() -> None:
    # l2c sim renders and steps; loading torch would cost it ~1.4 s and ~200 MB at every (re)start.
    code = "import sys, deploy.cli.sim; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
