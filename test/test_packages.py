"""Every package.xml lists exactly what its package imports, and the layers hold (the import-linter contract)."""

from __future__ import annotations

import ast
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / 'src'
PYTHON_PACKAGES = sorted(p.name for p in SRC.iterdir() if (p / 'setup.py').is_file())

# Python module -> the rosdep key a package.xml names it by (ROS packages keep their own name).
ROSDEP_KEYS = {
    'numpy': 'python3-numpy',
    'gtsam': 'python3-gtsam',
    'torch': 'python3-torch',
    'casadi': 'python3-casadi',
    'mcap': 'python3-mcap',
    'rosbags': 'python3-rosbags',
    'yaml': 'python3-yaml',
    'pyarrow': 'python3-pyarrow',
    'scipy': 'python3-scipy',
    'matplotlib': 'python3-matplotlib',
    'tqdm': 'python3-tqdm',
    'PIL': 'python3-pil',
    'ray': 'python3-ray',
}


def imported_modules(package: str) -> set[str]:
    """Top-level names of every module the package's sources import, stdlib and the package itself left out."""
    names: set[str] = set()
    for path in (SRC / package / package).rglob('*.py'):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names.update(alias.name.split('.')[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split('.')[0])
    return {n for n in names if n not in sys.stdlib_module_names and n not in (package, '__future__')}


def declared(package: str) -> set[str]:
    root = ET.parse(SRC / package / 'package.xml').getroot()
    return {e.text for tag in ('depend', 'exec_depend') for e in root.iter(tag) if e.text}


@pytest.mark.parametrize('package', PYTHON_PACKAGES)
def test_package_xml_lists_exactly_the_imports(package: str) -> None:
    needed = {ROSDEP_KEYS.get(name, name) for name in imported_modules(package)}
    assert declared(package) == needed, f'{package}/package.xml: missing {needed - declared(package)}, ' \
        f'not imported {declared(package) - needed}'


def test_import_layers_hold() -> None:
    """The contracts of pyproject.toml: tools > experiments > cores (independent) > ground; cores ROS-free."""
    result = subprocess.run(
        [str(Path(sys.executable).parent / 'lint-imports'), '--no-cache'],
        cwd=SRC.parent, capture_output=True, text=True, check=False,
    )
    assert result.returncode == 0, result.stdout[-3000:]
    assert '0 broken' in result.stdout


def test_planner_state_mirrors_the_message_constants() -> None:
    from dynoslam_common.planning import PlannerState
    from dynoslam_msgs.msg import PlannerStatus

    assert {state.name: state.value for state in PlannerState} == {
        name: getattr(PlannerStatus, name) for name in ('OPTIMAL', 'FALLBACK', 'STOPPED', 'GOAL_REACHED')
    }
