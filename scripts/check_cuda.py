"""Device check for a machine with a CUDA GPU (not part of the CPU test suite).

    source scripts/env.sh && python scripts/check_cuda.py

Renders a street scene with the torch backend on the CPU and with every backend available
on CUDA (the torch path on the GPU, and gsplat when it is installed); prints one JSON line
and exits non-zero when any GPU image differs from the CPU one by more than 1e-3.
"""

from __future__ import annotations

import json
import sys

import torch

from gsdrive_msgs_py.core import nuscenes_rig
from gsdrive_sim.core.procedural import StreetConfig, build_street
from gsdrive_sim.core.render import available_backends
from gsdrive_sim.core.render_rig import ego_pose, render_rig


def main() -> int:
    if not torch.cuda.is_available():
        print(json.dumps({'cuda': False, 'error': 'no CUDA device'}))
        return 2
    dev = torch.device('cuda')
    scene = build_street(0, StreetConfig(n_gaussians=50_000))
    rig = nuscenes_rig(224, 128)
    pose = ego_pose(0.0, -1.75, 0.0)
    ref = render_rig(scene, None, pose, rig, backend='torch', device='cpu')
    result = {'cuda': True, 'device': torch.cuda.get_device_name(0), 'backends': {}}
    ok = True
    for backend in available_backends(dev):
        out = render_rig(scene.to(dev), None, pose.to(dev), rig, backend=backend, device=dev)
        err = float((out.color.cpu() - ref.color).abs().max())
        result['backends'][backend] = {'max_abs_color_error': err}
        ok &= err < 1e-3
    print(json.dumps(result))
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
