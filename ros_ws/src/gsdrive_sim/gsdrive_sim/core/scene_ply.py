"""Gaussians to and from the common 3DGS `.ply` layout (static Gaussians only): x y z nx ny
nz f_dc_0..2 f_rest_* opacity scale_0..2 rot_0..3, float32, binary little endian (f_rest
channel-major, as 3DGS writes it). `gsdrive_sim.core.scene` re-exports both functions.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from gsdrive_sim.core.gaussians import GaussianSet, sh_degree_of


def _ply_names(s: int) -> list[str]:
    return (
        ['x', 'y', 'z', 'nx', 'ny', 'nz']
        + [f'f_dc_{i}' for i in range(3)]
        + [f'f_rest_{i}' for i in range(3 * (s - 1))]
        + ['opacity']
        + [f'scale_{i}' for i in range(3)]
        + [f'rot_{i}' for i in range(4)]
    )


def save_ply(path: str | Path, gaussians: GaussianSet) -> None:
    """Write Gaussians in the 3DGS `.ply` layout (f_rest channel-major, as 3DGS does)."""
    g = gaussians.detach().to('cpu')
    n, s = len(g), g.sh.shape[1]
    names = _ply_names(s)
    rest = g.sh[:, 1:].transpose(1, 2).reshape(n, -1)  # [N, 3 * (S - 1)], channel-major
    cols = (
        torch.cat(
            [
                g.means,
                torch.zeros(n, 3),
                g.sh[:, 0],
                rest,
                g.opacity_logits[:, None],
                g.log_scales,
                g.quats,
            ],
            dim=1,
        )
        .to(torch.float32)
        .numpy()
    )
    header = ['ply', 'format binary_little_endian 1.0', f'element vertex {n}']
    header += [f'property float {name}' for name in names] + ['end_header']
    with Path(path).open('wb') as f:
        f.write(('\n'.join(header) + '\n').encode('ascii'))
        f.write(np.ascontiguousarray(cols, dtype='<f4').tobytes())


def load_ply(path: str | Path, device: torch.device | str = 'cpu') -> GaussianSet:
    """Read Gaussians from a 3DGS `.ply` (binary little endian, float properties).

    Raises:
        ValueError: naming the file, for a missing file, a bad header, missing properties or
            a truncated body.
    """
    path = Path(path)
    try:
        blob = path.read_bytes()
    except OSError as exc:
        raise ValueError(f'ply file {path} is unreadable: {exc}') from exc
    end = blob.find(b'end_header\n')
    if not blob.startswith(b'ply\n') or end < 0:
        raise ValueError(f'ply file {path}: no "ply ... end_header" header')
    lines = blob[:end].decode('ascii', errors='replace').splitlines()
    if 'format binary_little_endian 1.0' not in lines:
        raise ValueError(f'ply file {path}: only binary_little_endian 1.0 is supported')
    n, props, in_vertex = None, [], False
    for line in lines:
        parts = line.split()
        if parts[:1] == ['element']:
            in_vertex = parts[1:2] == ['vertex']
            if in_vertex:
                try:
                    n = int(parts[2])
                except (IndexError, ValueError) as exc:
                    raise ValueError(f'ply file {path}: bad line {line!r}') from exc
        elif parts[:1] == ['property'] and in_vertex:
            if len(parts) != 3 or parts[1] != 'float':
                raise ValueError(f'ply file {path}: unsupported property {line!r}')
            props.append(parts[2])
    if n is None or n < 0:
        raise ValueError(f'ply file {path}: no vertex element')
    n_rest = sum(p.startswith('f_rest_') for p in props)
    if n_rest % 3:
        raise ValueError(f'ply file {path}: {n_rest} f_rest properties is not a multiple of 3')
    s = n_rest // 3 + 1
    try:
        sh_degree_of(s)
    except ValueError as exc:
        raise ValueError(f'ply file {path}: {exc}') from exc
    missing = [p for p in _ply_names(s) if p not in props and p not in ('nx', 'ny', 'nz')]
    if missing:
        raise ValueError(f'ply file {path}: missing properties {missing}')
    body = blob[end + len(b'end_header\n') :]
    need = n * len(props) * 4
    if len(body) < need:
        raise ValueError(f'ply file {path} is truncated: {len(body)} of {need} body bytes')
    table = np.frombuffer(body[:need], dtype='<f4').reshape(n, len(props))
    col = {p: i for i, p in enumerate(props)}

    def take(names: list[str]) -> torch.Tensor:
        return torch.from_numpy(table[:, [col[p] for p in names]].astype(np.float32))

    rest = take([f'f_rest_{i}' for i in range(3 * (s - 1))]).reshape(n, 3, s - 1)
    sh = torch.cat([take([f'f_dc_{i}' for i in range(3)])[:, None], rest.transpose(1, 2)], 1)
    g = GaussianSet(
        take(['x', 'y', 'z']),
        take([f'scale_{i}' for i in range(3)]),
        take([f'rot_{i}' for i in range(4)]),
        take(['opacity'])[:, 0],
        sh,
    )
    if not all(torch.isfinite(t).all() for t in g.tensors()):
        raise ValueError(f'ply file {path}: NaN/inf values')
    return g.to(device)
