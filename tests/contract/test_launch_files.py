"""The launch files, read with a stand-in for `launch` / `launch_ros` (not installable from
PyPI): the policy needs no argument (the shipped policy by default), and `namespace:=` is
the nodes' ROS namespace, never the removed `namespace` parameter."""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[2] / 'ros_ws' / 'src'


class _Recorded:
    def __init__(self, *args, **kwargs) -> None:
        self.args, self.kwargs = args, kwargs


class LaunchConfiguration(_Recorded):
    def __eq__(self, other: object) -> bool:
        return isinstance(other, LaunchConfiguration) and other.args == self.args


class DeclareLaunchArgument(_Recorded):
    pass


class Node(_Recorded):
    pass


@pytest.fixture
def launch_stub(monkeypatch) -> None:
    modules = {
        'launch': {'LaunchDescription': list},
        'launch.actions': {'DeclareLaunchArgument': DeclareLaunchArgument},
        'launch.substitutions': {
            'LaunchConfiguration': LaunchConfiguration,
            'PythonExpression': _Recorded,
        },
        'launch.conditions': {'IfCondition': _Recorded, 'UnlessCondition': _Recorded},
        'launch_ros': {},
        'launch_ros.actions': {'Node': Node},
    }
    for name, attrs in modules.items():
        monkeypatch.setitem(sys.modules, name, types.SimpleNamespace(**attrs))


def _describe(pkg: str, name: str) -> tuple[dict[str, _Recorded], list[Node]]:
    path = SRC / pkg / 'launch' / name
    spec = importlib.util.spec_from_file_location(f'_launch_{pkg}_{path.stem}', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    entities = module.generate_launch_description()
    args = {e.args[0]: e for e in entities if isinstance(e, DeclareLaunchArgument)}
    return args, [e for e in entities if isinstance(e, Node)]


@pytest.mark.parametrize(
    'pkg, name',
    [
        ('gsdrive_sim', 'sim.launch.py'),
        ('gsdrive_policy', 'policy.launch.py'),
        ('gsdrive_msgs_py', 'record.launch.py'),
        ('gsdrive_msgs_py', 'replay.launch.py'),
    ],
)
def test_namespace_is_the_nodes_ros_namespace(launch_stub, pkg: str, name: str) -> None:
    args, nodes = _describe(pkg, name)
    assert args['namespace'].kwargs['default_value'] == '/gsdrive'
    assert nodes
    for node in nodes:
        assert node.kwargs['namespace'] == LaunchConfiguration('namespace')
        for params in node.kwargs.get('parameters', []):
            assert 'namespace' not in params  # refused by the nodes


def test_policy_launch_needs_no_checkpoint(launch_stub) -> None:
    """`ros2 launch gsdrive_policy policy.launch.py` with no argument: every argument has a
    default, the checkpoint's empty (the node then loads the shipped policy)."""
    args, (node,) = _describe('gsdrive_policy', 'policy.launch.py')
    assert all('default_value' in a.kwargs for a in args.values()), list(args)
    assert args['checkpoint'].kwargs['default_value'] == ''
    assert node.kwargs['parameters'][0]['checkpoint'] == LaunchConfiguration('checkpoint')
