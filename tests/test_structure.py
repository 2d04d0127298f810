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
        for path in sorted((ROOT / package).rglob("*.py")):
            wrong = imported_packages(path) - allowed - {package}
            assert not wrong, f"{path.relative_to(ROOT)} imports {sorted(wrong)}"


def test_role_processes_load_no_trainer_code_and_no_gymnasium() -> None:
    code = ("import sys, deploy.cli.agent, deploy.cli.critic; "
            "print(sorted(m for m in sys.modules if m in ('gymnasium', 'pettingzoo') or m.startswith('deploy.serial')"
            " or m == 'deploy.build.env_adapter'))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_the_simulator_process_loads_no_torch() -> None:
    # l2c sim renders and steps; loading torch would cost it ~1.4 s and ~200 MB at every (re)start.
    code = "import sys, deploy.cli.sim; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


# deploy/'s subpackages, bottom to top: each may import itself, deploy.config and what is listed (cli: anything)
DEPLOY_ALLOWED = {
    "build": set(),
    "report": {"build"},
    "serial": {"build", "report"},
    "orchestrate": {"build", "report"},
    "cli": {"build", "report", "serial", "orchestrate"},
}
DEPLOY_TOP_LEVEL_MAX = 12
"""Modules directly in deploy/ (the rest lives in the subpackages above)."""
MODULE_LINES_MAX = 600
"""No project module longer than this: a file that grows past it holds more than one job."""
INSTANCE_ATTRIBUTES_MAX = 25
"""No class with more ``self.<name>`` attributes than this (the critic node once had 46)."""


def project_modules() -> list[Path]:
    return sorted(p for package in PROJECT for p in (ROOT / package).rglob("*.py"))


def deploy_subpackages_imported(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        modules = ([a.name for a in node.names] if isinstance(node, ast.Import)
                   else [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else [])
        for module in modules:
            parts = module.split(".")
            if parts[0] == "deploy" and len(parts) > 1 and parts[1] in DEPLOY_ALLOWED:
                names.add(parts[1])
    return names


def test_deploy_is_subpackages_that_import_downwards() -> None:
    top_level = sorted(p.name for p in (ROOT / "deploy").glob("*.py"))
    assert len(top_level) <= DEPLOY_TOP_LEVEL_MAX, top_level
    for package, allowed in DEPLOY_ALLOWED.items():
        folder = ROOT / "deploy" / package
        assert (folder / "__init__.py").exists(), f"deploy/{package} is not a package"
        for path in sorted(folder.rglob("*.py")):
            wrong = deploy_subpackages_imported(path) - allowed - {package}
            assert not wrong, f"{path.relative_to(ROOT)} imports deploy.{sorted(wrong)}"


def test_no_module_is_a_god_module() -> None:
    too_long = {str(p.relative_to(ROOT)): n for p in project_modules()
                if (n := len(p.read_text().splitlines())) > MODULE_LINES_MAX}
    assert not too_long, f"modules over {MODULE_LINES_MAX} lines: {too_long}"


def instance_attributes(cls: ast.ClassDef) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(cls):
        targets = (node.targets if isinstance(node, ast.Assign)
                   else [node.target] if isinstance(node, ast.AnnAssign | ast.AugAssign) else [])
        for target in targets:
            names |= {e.attr for e in ast.walk(target)
                      if isinstance(e, ast.Attribute) and isinstance(e.value, ast.Name) and e.value.id == "self"}
    return names


def test_no_class_holds_too_much_state() -> None:
    crowded = {}
    for path in project_modules():
        for cls in (n for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.ClassDef)):
            if len(attributes := instance_attributes(cls)) > INSTANCE_ATTRIBUTES_MAX:
                crowded[f"{path.relative_to(ROOT)}:{cls.name}"] = len(attributes)
    assert not crowded, f"classes over {INSTANCE_ATTRIBUTES_MAX} instance attributes: {crowded}"
