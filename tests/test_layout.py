"""The house's room sizes (issue 24): the nodes are thin shells, `Simulator` a facade, and no
file of the simulator's core grows past what a reader takes in (the procedural builder,
staged, excepted). Counted in lines, formatted as `make lint` formats."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / 'ros_ws' / 'src'
NODES = [
    SRC / 'gsdrive_sim' / 'gsdrive_sim' / 'ros' / 'sim_node.py',
    SRC / 'gsdrive_policy' / 'gsdrive_policy' / 'ros' / 'policy_node.py',
]
SIM_CORE = SRC / 'gsdrive_sim' / 'gsdrive_sim' / 'core'
STAGED = {SIM_CORE / 'procedural' / 'builder.py'}


def _lines(path: Path) -> int:
    return len(path.read_text().splitlines())


@pytest.mark.parametrize('path', NODES, ids=lambda p: p.name)
def test_node_files_are_shells(path: Path) -> None:
    assert _lines(path) <= 200, f'{path.relative_to(ROOT)}: {_lines(path)} lines (> 200)'


def test_simulator_is_a_facade() -> None:
    path = SIM_CORE / 'sim.py'
    tree = ast.parse(path.read_text())
    (cls,) = [n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == 'Simulator']
    length = cls.end_lineno - cls.lineno + 1
    assert length <= 150, f'Simulator is {length} lines (> 150)'
    assert _lines(path) <= 300, f'core/sim.py is {_lines(path)} lines (> 300)'


def test_no_sim_core_file_over_600_lines() -> None:
    long = {
        str(p.relative_to(ROOT)): _lines(p)
        for p in sorted(SIM_CORE.rglob('*.py'))
        if p not in STAGED and _lines(p) > 600
    }
    assert not long, long
