"""Nothing outside a package's `ros/` imports a Node module: recording an episode, training
and the benchmarks use the cores and the contract's codecs, not the sim or policy node."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / 'ros_ws' / 'src'
NODE_MODULES = ('gsdrive_sim.ros.sim_node', 'gsdrive_policy.ros.policy_node')


def _outside_ros() -> list[Path]:
    files = [
        *(ROOT / 'training').rglob('*.py'),
        *(ROOT / 'bench').rglob('*.py'),
        *(ROOT / 'scripts').rglob('*.py'),
    ]
    for pkg in ('gsdrive_msgs_py', 'gsdrive_sim', 'gsdrive_policy'):
        files += (SRC / pkg / pkg / 'core').rglob('*.py')
    return sorted(files)


def _imported(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f'{node.module}.{a.name}' for a in node.names)
    return names


def test_no_node_module_imported_outside_ros() -> None:
    files = _outside_ros()
    assert any(f.name == 'make_episodes.py' for f in files)
    offenders = {
        str(f.relative_to(ROOT)): sorted(_imported(f) & set(NODE_MODULES))
        for f in files
        if _imported(f) & set(NODE_MODULES)
    }
    assert not offenders, offenders


@pytest.mark.ros  # imports the built message packages (the recorder writes ROS messages)
def test_recording_an_episode_loads_no_node_module() -> None:
    code = (
        'import sys\nimport training.make_episodes\n'
        f'print(sorted(m for m in {NODE_MODULES!r} if m in sys.modules))'
    )
    out = subprocess.run(
        [sys.executable, '-c', code], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == '[]'
