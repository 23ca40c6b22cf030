"""GaussianScene: actor composition, SH rotation, scene files (.npz, .ply) and their errors,
and rendering through the rig on the ego pose."""

from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from gsdrive_msgs_py.core.rig import nuscenes_rig
from gsdrive_sim.core.gaussians import GaussianSet, quat_to_rotmat, sh_basis
from gsdrive_sim.core.road_map import Lane, RoadMap
from gsdrive_sim.core.scene import (
    ActorNode,
    GaussianScene,
    load_ply,
    load_scene,
    poses_to_matrices,
    rotmat_to_quat,
    save_ply,
    save_scene,
    sh_rotation_matrices,
)


def _random_set(n: int, degree: int = 0, seed: int = 0) -> GaussianSet:
    g = torch.Generator().manual_seed(seed)
    s = (degree + 1) ** 2
    return GaussianSet(
        torch.randn(n, 3, generator=g),
        torch.randn(n, 3, generator=g) - 2,
        torch.randn(n, 4, generator=g),
        torch.randn(n, generator=g),
        torch.randn(n, s, 3, generator=g),
    )


def _small_map() -> RoadMap:
    lane0 = Lane(0, 0, np.array([[0.0, -1.5], [50.0, -1.5]]), 3.0, successors=(1,))
    lane1 = Lane(1, 0, np.array([[50.0, -1.5], [80.0, -1.5]]), 3.0, predecessors=(0,))
    return RoadMap(
        (np.array([[0.0, -4.0], [80.0, -4.0], [80.0, 4.0], [0.0, 4.0]]),),
        (lane0, lane1),
        np.array([[20.0, -3.5, 0.0, 4.5, 1.8, 1.5, 0.0]]),
        ('parked_car',),
        np.array([[5.0, -1.5, 0.0]]),
        np.array([0]),
        np.array([5.0]),
    )


def _scene(degree: int = 0, with_map: bool = True) -> GaussianScene:
    actors = (
        ActorNode('a', 'car', (4.5, 1.8, 1.5), _random_set(7, degree, 1)),
        ActorNode('b', 'truck', (7.0, 2.4, 3.2), _random_set(5, degree, 2)),
    )
    return GaussianScene(
        _random_set(20, degree, 0),
        actors,
        _small_map() if with_map else None,
        {'seed': 3, 'note': 'test'},
    )


# --- compose -----------------------------------------------------------------------------------


def test_compose_places_actors_by_pose() -> None:
    scene = _scene()
    poses = torch.tensor([[10.0, 5.0, 0.0, math.pi / 2], [-3.0, 2.0, 0.5, 0.3]])
    out = scene.compose(poses)
    assert len(out) == scene.num_gaussians() == 32
    assert torch.equal(out.means[:20], scene.background.means)
    a = scene.actors[0].gaussians
    # yaw 90 deg: local (x, y, z) -> world (-y + 10, x + 5, z).
    expect = torch.stack([-a.means[:, 1] + 10, a.means[:, 0] + 5, a.means[:, 2]], 1)
    torch.testing.assert_close(out.means[20:27], expect, atol=1e-5, rtol=0)
    R_pose = poses_to_matrices(poses)[:, :3, :3]
    torch.testing.assert_close(
        quat_to_rotmat(out.quats[20:27]), R_pose[0] @ quat_to_rotmat(a.quats), atol=1e-5, rtol=0
    )
    torch.testing.assert_close(out.log_scales[20:27], a.log_scales)
    # [A, 4] and [A, 4, 4] poses agree.
    out_m = scene.compose(poses_to_matrices(poses))
    torch.testing.assert_close(out_m.means, out.means)


def test_compose_hides_actors_and_validates() -> None:
    scene = _scene()
    poses = torch.zeros(2, 4)
    out = scene.compose(poses, visible=torch.tensor([False, True]))
    assert len(out) == 20 + 5
    torch.testing.assert_close(out.means[20:], scene.actors[1].gaussians.means)
    assert len(scene.compose(poses, torch.tensor([False, False]))) == 20
    with pytest.raises(ValueError, match='actor_poses'):
        scene.compose(torch.zeros(3, 4))
    with pytest.raises(ValueError, match='actor_poses'):
        scene.compose(torch.zeros(2, 3))
    with pytest.raises(ValueError, match='required'):
        scene.compose(None)
    with pytest.raises(ValueError, match='visible'):
        scene.compose(poses, torch.tensor([1, 0]))


def test_compose_is_differentiable_in_poses() -> None:
    scene = _scene()
    poses = torch.tensor([[1.0, 2.0, 0.0, 0.4], [3.0, -1.0, 0.0, -0.2]], requires_grad=True)
    scene.compose(poses).means.sum().backward()
    assert poses.grad is not None and torch.isfinite(poses.grad).all()
    assert poses.grad[:, 0].abs().min() > 0  # x moves every actor Gaussian


@pytest.mark.parametrize('degree', [1, 2, 3])
def test_sh_rotates_with_the_actor(degree: int) -> None:
    scene = _scene(degree)
    R = torch.tensor([[0.36, -0.48, 0.8], [0.8, 0.6, 0.0], [-0.48, 0.64, 0.6]])
    T = torch.eye(4).repeat(2, 1, 1)
    T[1, :3, :3] = R
    out = scene.compose(T)
    sh_box = scene.actors[1].gaussians.sh  # [5, S, 3]
    sh_world = out.sh[27:]
    d = torch.nn.functional.normalize(
        torch.randn(16, 3, generator=torch.Generator().manual_seed(5)), dim=1
    )
    col_world = torch.einsum('ms,nsc->nmc', sh_basis(d, degree), sh_world)
    col_box = torch.einsum('ms,nsc->nmc', sh_basis(d @ R, degree), sh_box)  # R^T d
    torch.testing.assert_close(col_world, col_box, atol=2e-4, rtol=0)
    # Identity rotation leaves the coefficients alone.
    D = sh_rotation_matrices(torch.eye(3)[None].double(), degree)
    torch.testing.assert_close(D[0], torch.eye((degree + 1) ** 2).double(), atol=1e-9, rtol=0)


def test_rotmat_to_quat_round_trips() -> None:
    q = torch.nn.functional.normalize(
        torch.randn(64, 4, generator=torch.Generator().manual_seed(1)), dim=1
    ).double()
    q2 = rotmat_to_quat(quat_to_rotmat(q))
    torch.testing.assert_close(quat_to_rotmat(q2), quat_to_rotmat(q), atol=1e-9, rtol=0)


def test_scene_rejects_mixed_sh_and_duplicate_ids() -> None:
    with pytest.raises(ValueError, match='SH degree'):
        GaussianScene(_random_set(3, 0), (ActorNode('a', 'car', (1, 1, 1), _random_set(3, 1)),))
    with pytest.raises(ValueError, match='unique'):
        GaussianScene(
            _random_set(3),
            (
                ActorNode('a', 'car', (1, 1, 1), _random_set(2)),
                ActorNode('a', 'car', (1, 1, 1), _random_set(2)),
            ),
        )
    with pytest.raises(ValueError, match='size'):
        ActorNode('a', 'car', (1.0, -1.0, 1.0), _random_set(2))


# --- scene files --------------------------------------------------------------------------------


def _assert_same_scene(a: GaussianScene, b: GaussianScene) -> None:
    for x, y in zip(a.background.tensors(), b.background.tensors(), strict=True):
        assert torch.equal(x, y)
    assert [(n.actor_id, n.category, n.size) for n in a.actors] == [
        (n.actor_id, n.category, n.size) for n in b.actors
    ]
    for na, nb in zip(a.actors, b.actors, strict=True):
        for x, y in zip(na.gaussians.tensors(), nb.gaussians.tensors(), strict=True):
            assert torch.equal(x, y)
    assert a.metadata == b.metadata
    assert (a.road_map is None) == (b.road_map is None)
    if a.road_map is not None:
        ma, mb = a.road_map, b.road_map
        for pa, pb in zip(ma.drivable_polygons, mb.drivable_polygons, strict=True):
            assert np.array_equal(pa, pb)
        assert [ln.to_json() for ln in ma.lanes] == [ln.to_json() for ln in mb.lanes]
        for la, lb in zip(ma.lanes, mb.lanes, strict=True):
            assert np.array_equal(la.centreline, lb.centreline)
        for name in ('obstacles', 'spawn_points', 'spawn_lane_ids', 'spawn_s_m'):
            assert np.array_equal(getattr(ma, name), getattr(mb, name))
        assert ma.obstacle_categories == mb.obstacle_categories


@pytest.mark.parametrize('compressed', [False, True])
def test_save_load_round_trip_is_exact(tmp_path: Path, compressed: bool) -> None:
    scene = _scene(degree=2)
    path = tmp_path / 'scene.npz'
    scene.save(path, compressed=compressed)
    _assert_same_scene(scene, GaussianScene.load(path))
    no_map = GaussianScene(_random_set(4), (), None, {})
    save_scene(tmp_path / 'bare.npz', no_map)
    _assert_same_scene(no_map, load_scene(tmp_path / 'bare.npz'))


def _rewrite(src: Path, dst: Path, edit) -> None:
    with np.load(src) as data:
        arrays = {k: data[k] for k in data.files}
    edit(arrays)
    with dst.open('wb') as f:
        np.savez(f, **arrays)


def test_truncated_or_foreign_files_raise_naming_the_file(tmp_path: Path) -> None:
    good = tmp_path / 'good.npz'
    save_scene(good, _scene())
    blob = good.read_bytes()
    for cut in (10, len(blob) // 2, len(blob) - 30):
        bad = tmp_path / f'cut{cut}.npz'
        bad.write_bytes(blob[:cut])
        with pytest.raises(ValueError, match=f'cut{cut}.npz'):
            load_scene(bad)
    # Files that are no scene say so (not numpy's allow_pickle message for a text file).
    text = tmp_path / 'text.npz'
    text.write_text('not a scene')
    with pytest.raises(ValueError, match='text.npz is not a GSDrive scene file'):
        load_scene(text)
    with pytest.raises(ValueError, match='does not exist'):
        load_scene(tmp_path / 'missing.npz')
    single = tmp_path / 'single.npy'
    np.save(single, np.zeros(3))
    with pytest.raises(ValueError, match='single.npy is not a GSDrive scene file'):
        load_scene(single)
    other = tmp_path / 'other.npz'
    np.savez(other, weights=np.zeros(3))
    with pytest.raises(ValueError, match='other.npz is not a GSDrive scene file'):
        load_scene(other)


def test_corrupt_member_raises(tmp_path: Path) -> None:
    good = tmp_path / 'good.npz'
    save_scene(good, _scene())
    bad = tmp_path / 'flipped.npz'
    with zipfile.ZipFile(good) as zin, zipfile.ZipFile(bad, 'w') as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == 'background.means.npy':
                data = data[:60]
            zout.writestr(item, data)
    with pytest.raises(ValueError, match='flipped.npz'):
        load_scene(bad)


@pytest.mark.parametrize(
    'edit, message',
    [
        (lambda a: a.pop('background.means'), "missing array 'background.means'"),
        (lambda a: a.pop('actors.offsets'), "missing array 'actors.offsets'"),
        (lambda a: a.pop('map.lane_points'), "missing array 'map.lane_points'"),
        (lambda a: a.pop('meta'), 'is not a GSDrive scene file'),
        (
            lambda a: a.__setitem__('background.quats', a['background.quats'][:, :3]),
            "'background.quats' has shape",
        ),
        (lambda a: a.__setitem__('background.sh', a['background.sh'][:5]), "'background.sh'"),
        (lambda a: a.__setitem__('actors.sizes', a['actors.sizes'][:1]), "'actors.sizes'"),
        (lambda a: a.__setitem__('actors.offsets', np.array([0, 9, 13])), 'offsets'),
        (lambda a: a.__setitem__('map.obstacles', np.zeros((1, 5))), "'map.obstacles'"),
        (lambda a: a.__setitem__('background.means', a['background.means'] * np.nan), 'NaN'),
        (
            lambda a: a.__setitem__('background.means', a['background.means'].astype(np.int32)),
            'dtype',
        ),
    ],
)
def test_wrong_keys_and_shapes_raise(tmp_path: Path, edit, message: str) -> None:
    good = tmp_path / 'good.npz'
    save_scene(good, _scene())
    bad = tmp_path / 'bad.npz'
    _rewrite(good, bad, edit)
    with pytest.raises(ValueError, match='bad.npz') as err:
        load_scene(bad)
    assert message in str(err.value)


@pytest.mark.parametrize(
    'change, message',
    [
        ({'version': 99}, 'unsupported version 99'),
        ({'version': '1'}, 'unsupported version'),
        ({'format': 'something.else'}, 'meta.format'),
        ({'sh_degree': 7}, 'malformed meta'),
        ({'actors': [{'id': 'a'}]}, 'malformed meta'),
    ],
)
def test_bad_meta_raises(tmp_path: Path, change: dict, message: str) -> None:
    good = tmp_path / 'good.npz'
    save_scene(good, _scene())
    bad = tmp_path / 'meta.npz'

    def edit(arrays: dict) -> None:
        meta = json.loads(arrays['meta'].tobytes())
        meta.update(change)
        arrays['meta'] = np.frombuffer(json.dumps(meta).encode(), np.uint8)

    _rewrite(good, bad, edit)
    with pytest.raises(ValueError, match='meta.npz') as err:
        load_scene(bad)
    assert message in str(err.value)


def test_bad_lane_reference_in_file_raises(tmp_path: Path) -> None:
    good = tmp_path / 'good.npz'
    save_scene(good, _scene())
    bad = tmp_path / 'lanes.npz'

    def edit(arrays: dict) -> None:
        meta = json.loads(arrays['meta'].tobytes())
        meta['map']['lanes'][0]['successors'] = [7]
        arrays['meta'] = np.frombuffer(json.dumps(meta).encode(), np.uint8)

    _rewrite(good, bad, edit)
    with pytest.raises(ValueError, match='unknown lane 7'):
        load_scene(bad)


@pytest.mark.parametrize('degree', [0, 3])
def test_ply_round_trip_and_errors(tmp_path: Path, degree: int) -> None:
    g = _random_set(33, degree)
    path = tmp_path / 'static.ply'
    save_ply(path, g)
    back = load_ply(path)
    for x, y in zip(g.tensors(), back.tensors(), strict=True):
        assert torch.equal(x, y)
    blob = path.read_bytes()
    (tmp_path / 'short.ply').write_bytes(blob[:-10])
    with pytest.raises(ValueError, match='short.ply is truncated'):
        load_ply(tmp_path / 'short.ply')
    (tmp_path / 'noprop.ply').write_bytes(blob.replace(b'property float opacity\n', b''))
    with pytest.raises(ValueError, match='missing properties'):
        load_ply(tmp_path / 'noprop.ply')
    (tmp_path / 'junk.ply').write_bytes(b'hello')
    with pytest.raises(ValueError, match='junk.ply'):
        load_ply(tmp_path / 'junk.ply')


# --- render_rig ---------------------------------------------------------------------------------


def test_rig_viewmats_put_the_cameras_on_the_ego() -> None:
    from gsdrive_sim.core.render_rig import ego_pose, rig_viewmats

    rig = nuscenes_rig(448, 256)
    T = ego_pose(100.0, -20.0, math.pi / 2)  # facing +y
    V = rig_viewmats(T, rig)
    # A world point 20 m ahead of the ego at camera height is straight ahead of 'front'.
    p = torch.tensor([100.0, 0.0, 1.51, 1.0], dtype=torch.float64)
    cam = V[rig.names.index('front')] @ p
    assert abs(cam[0]) < 1e-9 and abs(cam[1]) < 1e-9
    assert cam[2] == pytest.approx(20.0 - 1.70)
    cam_back = V[rig.names.index('back')] @ p
    assert cam_back[2] < 0  # behind the back camera
    # Each viewmat inverts T_world_ego @ T_ego_camera.
    T_ec = torch.from_numpy(rig.T_ego_camera)
    eye = V @ (T[None] @ T_ec)
    torch.testing.assert_close(eye, torch.eye(4, dtype=torch.float64).expand(6, 4, 4))


def test_render_rig_renders_actors_and_sky() -> None:
    from gsdrive_sim.core.render_rig import SKY_ZENITH_RGB, ego_pose, render_rig

    rig = nuscenes_rig(64, 32)
    n = 60
    g = torch.Generator().manual_seed(0)
    box = GaussianSet.from_rgb(
        torch.rand(n, 3, generator=g) * torch.tensor([4.0, 1.8, 1.4])
        - torch.tensor([2.0, 0.9, 0.0]),
        torch.full((n, 3), 0.4),
        torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        torch.full((n,), 0.95),
        torch.tensor([[0.9, 0.1, 0.1]]).repeat(n, 1),
    )
    far = GaussianSet.from_rgb(
        torch.tensor([[0.0, 0.0, -50.0]]),
        torch.ones(1, 3),
        torch.tensor([[1.0, 0, 0, 0]]),
        torch.full((1,), 0.5),
        torch.ones(1, 3) * 0.5,
    )
    scene = GaussianScene(far, (ActorNode('car', 'car', (4, 1.8, 1.4), box),))
    out = render_rig(
        scene, torch.tensor([[12.0, 0.0, 0.0, 0.0]]), ego_pose(0.0, 0.0, 0.0), rig, backend='torch'
    )
    assert out.color.shape == (6, 32, 64, 3) and out.alpha.shape == (6, 32, 64)
    front, back = rig.names.index('front'), rig.names.index('back')
    centre = out.color[front, 16:22, 28:36]
    assert (centre[..., 0] > centre[..., 1] + 0.3).all()  # the red car straight ahead
    assert out.alpha[back].max() < 1e-3  # nothing behind
    top = out.color[back, 0, 32]
    assert top[2] > top[0]  # blue sky up there
    from gsdrive_sim.core.render_rig import GROUND_HAZE_RGB

    torch.testing.assert_close(
        out.color[back, -1, 32], torch.tensor(GROUND_HAZE_RGB), atol=1e-3, rtol=0
    )  # below the horizon
    hidden = render_rig(
        scene,
        torch.tensor([[12.0, 0.0, 0.0, 0.0]]),
        ego_pose(0.0, 0.0, 0.0),
        rig,
        backend='torch',
        visible=torch.tensor([False]),
    )
    assert hidden.alpha[front].max() < 1e-3
    assert SKY_ZENITH_RGB[2] > SKY_ZENITH_RGB[0]
