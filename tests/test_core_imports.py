"""Every `core/` module imports with rclpy and all ROS message modules hidden."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / 'ros_ws' / 'src'
PACKAGES = ('gsdrive_msgs_py', 'gsdrive_sim', 'gsdrive_policy')

_BLOCKER = r"""
import importlib, importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        top = name.split('.')[0]
        if top in ('rclpy', 'rosidl_runtime_py', 'rcl_interfaces', 'builtin_interfaces') \
                or top.endswith('_msgs') or top.endswith('_interfaces') \
                or top.endswith('_srvs'):
            raise ImportError(f'core imported ROS module {name}')
        return None
sys.meta_path.insert(0, Block())
for mod in MODULES:
    importlib.import_module(mod)
print('imported', len(MODULES))
"""


def core_modules() -> list[str]:
    mods = []
    for pkg in PACKAGES:
        core = SRC / pkg / pkg / 'core'
        for f in sorted(core.rglob('*.py')):
            rel = f.relative_to(SRC / pkg).with_suffix('')
            parts = list(rel.parts)
            if parts[-1] == '__init__':
                parts = parts[:-1]
            mods.append('.'.join(parts))
    return mods


def test_core_modules_import_without_ros() -> None:
    mods = core_modules()
    assert 'gsdrive_msgs_py.core.episode' in mods and 'gsdrive_sim.core' in mods
    code = f'MODULES = {mods!r}\n' + _BLOCKER
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert f'imported {len(mods)}' in out.stdout


def test_blocker_catches_a_ros_import() -> None:
    code = "MODULES = ['gsdrive_msgs_py.ros.codecs']\n" + _BLOCKER
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and 'core imported ROS module' in out.stderr
