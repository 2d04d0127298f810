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


def test_the_protocol_machines_load_no_zenoh() -> None:
    # The state machines are pure (docs/architecture.md): tests drive them without a bus, so none may load Zenoh.
    code = ("import sys, agents.protocol, critic.protocol, simulator.protocol, protocol.outbox, agents.update_round, "
            "critic.update_round; print('zenoh' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_the_supervisor_of_l2c_up_loads_neither_torch_nor_mujoco() -> None:
    # It starts and watches processes (its in-run evaluations are children): torch would cost it ~220 MB resident,
    # MuJoCo ~60 MB, in a run whose memory issue 27 counts.
    code = ("import sys, tempfile, deploy.cli.up\n"
            "from deploy.report.metrics import MetricsWriter\n"  # what it keeps while the run goes, TensorBoard too
            "w = MetricsWriter(tempfile.mkdtemp()); w.write(1, 'critic', {'critic/loss': 1.0}); w.close()\n"
            "print(sorted(m for m in ('torch', 'mujoco', 'cv2') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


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
"""No class with more instance attributes than this (the critic node once had 46): its ``self.<name>`` attributes
and its dataclass fields, those of its project bases included."""
FLAT_CONFIG_RECORDS = {"simulator/config.py:SimConfig", "agents/config.py:AgentConfig"}
"""Settings records whose every field is one flag and one TOML key of a role (``deploy.config``): they hold no state
of a running node, and splitting them would rename the flags and the keys of every saved run config."""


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


def is_dataclass(cls: ast.ClassDef) -> bool:
    for decorator in cls.decorator_list:
        call = decorator.func if isinstance(decorator, ast.Call) else decorator
        if (call.attr if isinstance(call, ast.Attribute) else getattr(call, "id", "")) == "dataclass":
            return True
    return False


def dataclass_fields(cls: ast.ClassDef, classes: dict[str, list[ast.ClassDef]]) -> set[str]:
    """The annotated class-level fields of ``cls`` if it is a dataclass, and of its project bases that are."""
    names = {node.target.id for node in cls.body
             if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
             and "ClassVar" not in ast.unparse(node.annotation)} if is_dataclass(cls) else set()
    for base in cls.bases:
        name = base.attr if isinstance(base, ast.Attribute) else base.id if isinstance(base, ast.Name) else ""
        for base_cls in classes.get(name, []):  # a name two modules define counts both: stricter, never looser
            names |= dataclass_fields(base_cls, classes)
    return names


def project_classes() -> tuple[dict[str, ast.ClassDef], dict[str, list[ast.ClassDef]]]:
    """Every class of the project by ``<module path>:<name>``, and by name alone (how a base class is named)."""
    where: dict[str, ast.ClassDef] = {}
    by_name: dict[str, list[ast.ClassDef]] = {}
    for path in project_modules():
        for cls in (n for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.ClassDef)):
            where[f"{path.relative_to(ROOT)}:{cls.name}"] = cls
            by_name.setdefault(cls.name, []).append(cls)
    return where, by_name


def test_no_class_holds_too_much_state() -> None:
    where, by_name = project_classes()
    crowded = {name: n for name, cls in where.items() if name not in FLAT_CONFIG_RECORDS
               and (n := len(instance_attributes(cls) | dataclass_fields(cls, by_name))) > INSTANCE_ATTRIBUTES_MAX}
    assert not crowded, f"classes over {INSTANCE_ATTRIBUTES_MAX} instance attributes: {crowded}"


def test_the_flat_config_records_still_need_their_exemption() -> None:
    where, by_name = project_classes()
    for name in FLAT_CONFIG_RECORDS:
        assert len(dataclass_fields(where[name], by_name)) > INSTANCE_ATTRIBUTES_MAX, f"{name} needs no exemption"
