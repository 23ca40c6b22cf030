"""The shared geometry (`gsdrive_msgs_py.core.geometry`) and its torch twins agree, and the
numpy module stays free of torch (the codecs and the MCAP reader import it)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from gsdrive_msgs_py.core import geometry as g
from gsdrive_msgs_py.core import geometry_torch as gt


def test_angle_wrap_twins_agree() -> None:
    a = np.linspace(-20.0, 20.0, 4001)
    np.testing.assert_allclose(g.wrap_angle(a), gt.wrap_angle(torch.tensor(a)).numpy(), atol=1e-12)
    w = g.wrap_angle(a)
    assert (w >= -math.pi).all() and (w <= math.pi).all()
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)


def test_frame_changes_are_twins_and_inverse() -> None:
    rng = np.random.default_rng(0)
    pts, xy, yaw = rng.normal(size=(7, 2)) * 10, np.array([3.0, -2.0]), 0.7
    ego = g.world_to_ego(pts, xy, yaw)
    want = gt.world_to_ego(
        torch.tensor(pts)[None], torch.tensor(xy)[None], torch.tensor([yaw], dtype=torch.float64)
    )[0].numpy()
    np.testing.assert_allclose(ego, want, atol=1e-12)
    np.testing.assert_allclose(g.ego_to_world(ego, xy, yaw), pts, atol=1e-12)
    np.testing.assert_allclose(
        g.world_to_ego([[3.0 + math.cos(yaw), -2.0 + math.sin(yaw)]], xy, yaw),
        [[1.0, 0.0]],
        atol=1e-12,
    )


def test_polyline_projection_twins_agree_and_follow_the_window() -> None:
    # A hairpin: the way back passes 2 m from the way out.
    poly = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 2.0], [0.0, 2.0]])
    start, seg = poly[:-1], np.diff(poly, axis=0)
    len2 = (seg * seg).sum(1)
    seg_len, seg_s = np.sqrt(len2), g.arc_length(poly)[:-1]
    np.testing.assert_allclose(g.arc_length(poly), [0.0, 20.0, 22.0, 42.0])
    xy = np.array([[5.0, 0.9], [5.0, 1.1]])
    s, k = g.project_to_polyline(xy, start, seg, len2, seg_len, seg_s)
    np.testing.assert_allclose(s, [5.0, 37.0])
    # Following the way out (previous s = 4), the point nearer the way back stays on it.
    s_w, k_w = g.project_to_polyline(
        xy, start, seg, len2, seg_len, seg_s, np.array([4.0, 4.0]), 2.0, 10.0
    )
    np.testing.assert_allclose(s_w, [5.0, 5.0])
    t = [torch.tensor(v) for v in (xy, start, seg, len2, seg_len, seg_s)]
    ts, tk = gt.project_to_polyline(*t, torch.tensor([4.0, 4.0]), 2.0, 10.0)
    np.testing.assert_array_equal(ts.numpy(), s_w)
    np.testing.assert_array_equal(tk.numpy(), k_w)
    np.testing.assert_allclose(
        gt.polyline_point(
            torch.tensor([5.0, 21.0, 99.0]), torch.tensor(g.arc_length(poly)), torch.tensor(poly)
        ).numpy(),
        [[5.0, 0.0], [20.0, 1.0], [0.0, 2.0]],
    )


def test_quaternion_twins_agree() -> None:
    rng = np.random.default_rng(1)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = gt.quat_to_rotmat(torch.tensor(q))
    back = gt.rotmat_to_quat(R).numpy()
    np.testing.assert_allclose(np.abs((back * q).sum(1)), 1.0, atol=1e-12)
    np_back = g.rotmat_to_quat(R.numpy())
    np.testing.assert_allclose(np.abs((np_back * q).sum(1)), 1.0, atol=1e-12)
    p = q[::-1].copy()
    np.testing.assert_allclose(
        g.quat_multiply(q, p),
        gt.quat_multiply(torch.tensor(q), torch.tensor(p)).numpy(),
        atol=1e-12,
    )
    w, x, y, z = g.rotmat_to_quat_wxyz(R[0].numpy())
    np.testing.assert_allclose(abs(np.dot([w, x, y, z], q[0])), 1.0, atol=1e-12)


def test_the_numpy_geometry_imports_no_torch() -> None:
    code = (
        'import sys; import gsdrive_msgs_py.core.geometry; sys.exit(int("torch" in sys.modules))'
    )
    env = {**os.environ, 'PYTHONPATH': str(Path(g.__file__).parents[2])}
    assert subprocess.run([sys.executable, '-c', code], env=env, timeout=60).returncode == 0
