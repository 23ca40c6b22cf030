"""A Gaussian street scene: static background + actor nodes, and its file formats.

Actors follow dynamic street-scene 3DGS: each actor's Gaussians live in its own box frame
and are placed in the world by the actor's pose at render time (`GaussianScene.compose`).

Box frame of an actor: origin at the centre of the box's footprint on the ground (the middle
of the bottom face), x forward along the length, y left, z up; the box spans
[-l/2, l/2] x [-w/2, w/2] x [0, h] for size (l, w, h). A pose (x, y, z, yaw) puts that
origin at (x, y, z) in the world, so a vehicle on flat ground has z = 0.

Scene file (`.npz`, written by `save_scene`, read by `load_scene`), format version 1. An
uncompressed numpy zip archive (or compressed, `np.load` reads both) with these arrays:

    meta                    uint8 [B]     UTF-8 JSON, see below
    background.means        float32 [N, 3]   world frame [m]
    background.log_scales   float32 [N, 3]
    background.quats        float32 [N, 4]   (w, x, y, z)
    background.opacity_logits float32 [N]
    background.sh           float32 [N, S, 3]  S = (sh_degree + 1)^2
    actors.means ... actors.sh   the same for all actors' Gaussians, concatenated [M, ...]
    actors.offsets          int64 [A + 1]  actor i owns rows offsets[i]:offsets[i + 1]
    actors.sizes            float64 [A, 3] box (length, width, height) [m]
    map.*                   only when meta['map'] is not null (see `RoadMap`):
      map.drivable_points float64 [V, 2], map.drivable_offsets int64 [P + 1],
      map.lane_points float64 [Q, 2], map.lane_offsets int64 [L + 1],
      map.obstacles float64 [O, 7], map.spawn_points float64 [S, 3],
      map.spawn_lane_ids int64 [S], map.spawn_s float64 [S]

`meta` = {"format": "gsdrive.gaussian_scene", "version": 1, "sh_degree": int,
"actors": [{"id": str, "category": str}, ...], "map": null | {"lanes": [per-lane
attributes of `Lane.to_json`], "obstacle_categories": [str], "raster_resolution_m": float},
"metadata": {free JSON: seed, layout, builder config, ...}}.

The static part can also go to and from the common 3DGS `.ply` layout (`scene_ply.save_ply`,
`load_ply`, re-exported here: x y z nx ny nz f_dc_0..2 f_rest_* opacity scale_0..2 rot_0..3,
float32, binary little endian), which 3DGS viewers read.
"""

from __future__ import annotations

import json
import logging
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from gsdrive_msgs_py.core.geometry_torch import (  # noqa: F401 (re-exported)
    quat_multiply,
    rotmat_to_quat,
)
from gsdrive_sim.core.gaussians import GaussianSet, num_sh_coeffs, sh_basis, sh_degree_of
from gsdrive_sim.core.road_map import OBSTACLE_COLUMNS, Lane, RoadMap
from gsdrive_sim.core.scene_ply import load_ply, save_ply  # noqa: F401 (re-exported)

logger = logging.getLogger(__name__)

SCENE_FORMAT = 'gsdrive.gaussian_scene'
SCENE_VERSION = 1
_FIELDS = ('means', 'log_scales', 'quats', 'opacity_logits', 'sh')


@dataclass(frozen=True, eq=False)
class ActorNode:
    """One actor: its Gaussians in its own box frame (see the module docstring).

    Attributes:
        actor_id: Unique id within the scene.
        category: 'car', 'van', 'truck', 'bus', ...
        size: [3] box (length, width, height) [m].
        gaussians: The actor's Gaussians in its box frame.
    """

    actor_id: str
    category: str
    size: tuple[float, float, float]
    gaussians: GaussianSet

    def __post_init__(self) -> None:
        size = tuple(float(v) for v in self.size)
        if len(size) != 3 or not all(math.isfinite(v) and v > 0 for v in size):
            raise ValueError(
                f'actor {self.actor_id!r}: size must be 3 positive floats, got {self.size}'
            )
        object.__setattr__(self, 'size', size)


@dataclass(frozen=True, eq=False)
class GaussianScene:
    """Static background Gaussians (world frame) + actor nodes (box frames) + road map.

    Attributes:
        background: Static Gaussians in the world frame.
        actors: Actor nodes; their SH degree must match the background's.
        road_map: Drivable area, lanes, obstacles and spawn points (None if unknown).
        metadata: JSON-serialisable description (seed, layout, builder config, ...).
    """

    background: GaussianSet
    actors: tuple[ActorNode, ...] = ()
    road_map: RoadMap | None = None
    metadata: dict = field(default_factory=dict)
    _cache: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, 'actors', tuple(self.actors))
        ids = [a.actor_id for a in self.actors]
        if len(set(ids)) != len(ids):
            raise ValueError(f'actor ids must be unique, got {ids}')
        for a in self.actors:
            if a.gaussians.sh.shape[1] != self.background.sh.shape[1]:
                raise ValueError(
                    f'actor {a.actor_id!r} has SH degree {a.gaussians.sh_degree}, '
                    f'background has {self.background.sh_degree}'
                )
            if a.gaussians.device != self.background.device:
                raise ValueError(
                    f'actor {a.actor_id!r} lives on {a.gaussians.device}, '
                    f'background on {self.background.device}'
                )
        try:
            json.dumps(self.metadata)
        except TypeError as exc:
            raise ValueError(f'scene metadata is not JSON-serialisable: {exc}') from exc

    @property
    def num_actors(self) -> int:
        return len(self.actors)

    @property
    def device(self) -> torch.device:
        return self.background.device

    def num_gaussians(self) -> int:
        """Background plus every actor's Gaussians (the size of `compose` with all shown)."""
        return len(self.background) + sum(len(a.gaussians) for a in self.actors)

    def to(self, device: torch.device | str) -> GaussianScene:
        actors = tuple(
            ActorNode(a.actor_id, a.category, a.size, a.gaussians.to(device)) for a in self.actors
        )
        return GaussianScene(self.background.to(device), actors, self.road_map, self.metadata)

    def with_actors(self, actors: tuple[ActorNode, ...] | list[ActorNode]) -> GaussianScene:
        """The same background and map with another set of actors."""
        return GaussianScene(self.background, tuple(actors), self.road_map, self.metadata)

    def actor_sizes(self) -> torch.Tensor:  # [A, 3]
        return torch.tensor([a.size for a in self.actors], dtype=torch.float64).reshape(-1, 3)

    def _actor_table(self) -> tuple[GaussianSet | None, torch.Tensor]:
        """All actors' Gaussians concatenated and the actor index of each row (cached)."""
        if 'table' not in self._cache:
            if self.actors:
                cat = GaussianSet.cat([a.gaussians for a in self.actors])
                counts = torch.tensor([len(a.gaussians) for a in self.actors])
                index = torch.repeat_interleave(torch.arange(len(self.actors)), counts)
                self._cache['table'] = (cat, index.to(self.device))
            else:
                self._cache['table'] = (None, torch.zeros(0, dtype=torch.long))
        return self._cache['table']

    def compose(
        self, actor_poses: torch.Tensor | None = None, visible: torch.Tensor | None = None
    ) -> GaussianSet:
        """All Gaussians in the world frame for one set of actor poses.

        Means are rotated and translated, quaternions pre-multiplied by the pose rotation and,
        for SH degree > 0, the view-dependent coefficients rotated with the actor (degree 0 is
        rotation-invariant). Differentiable with respect to the poses and every Gaussian.

        Args:
            actor_poses: [A, 4, 4] T_world_box, or [A, 4] (x, y, z, yaw) [m, rad]; may be None
                when the scene has no actors.
            visible: [A] bool, False hides an actor (default: all shown).

        Returns:
            The background followed by the visible actors' Gaussians, in actor order.
        """
        n_act = len(self.actors)
        if n_act == 0 or (visible is not None and not bool(visible.any())):
            if actor_poses is not None and actor_poses.shape[0] != n_act:
                raise ValueError(
                    f'actor_poses has {actor_poses.shape[0]} rows, scene has {n_act} actors'
                )
            return self.background
        if actor_poses is None:
            raise ValueError(f'the scene has {n_act} actors: actor_poses is required')
        T = poses_to_matrices(actor_poses, n_act).to(self.device)  # [A, 4, 4]
        table, index = self._actor_table()
        assert table is not None
        if visible is not None:
            visible = torch.as_tensor(visible, device=self.device)
            if tuple(visible.shape) != (n_act,) or visible.dtype != torch.bool:
                raise ValueError(
                    f'visible must be a [{n_act}] bool tensor, got '
                    f'{visible.dtype} {list(visible.shape)}'
                )
            keep = visible[index]
            table = GaussianSet(*(t[keep] for t in table.tensors()))
            index = index[keep]
        dtype = table.means.dtype
        R = T[:, :3, :3].to(dtype)  # [A, 3, 3]
        t = T[:, :3, 3].to(dtype)  # [A, 3]
        means = torch.einsum('nij,nj->ni', R[index], table.means) + t[index]
        q_pose = rotmat_to_quat(R)  # [A, 4]
        quats = quat_multiply(q_pose[index], table.quats)
        sh = table.sh
        if sh.shape[1] > 1:
            D = sh_rotation_matrices(R, sh_degree_of(sh.shape[1]))  # [A, S, S]
            sh = torch.einsum('nij,njc->nic', D[index], sh)
        actors = GaussianSet(means, table.log_scales, quats, table.opacity_logits, sh)
        return GaussianSet.cat([self.background, actors])

    def save(self, path: str | Path, compressed: bool = False) -> None:
        save_scene(path, self, compressed)

    @staticmethod
    def load(path: str | Path, device: torch.device | str = 'cpu') -> GaussianScene:
        return load_scene(path, device)


# --- poses, quaternions, SH rotation (torch) -------------------------------------------------


def poses_to_matrices(poses: torch.Tensor, n: int | None = None) -> torch.Tensor:
    """[A, 4, 4] matrices or [A, 4] (x, y, z, yaw) -> [A, 4, 4] float64-or-input-dtype."""
    poses = torch.as_tensor(poses)
    if n is not None and (poses.ndim < 1 or poses.shape[0] != n):
        raise ValueError(f'actor_poses must have {n} rows, got shape {list(poses.shape)}')
    if poses.ndim == 3 and poses.shape[1:] == (4, 4):
        return poses
    if poses.ndim == 2 and poses.shape[1] == 4:
        x, y, z, yaw = poses.unbind(-1)
        c, s = torch.cos(yaw), torch.sin(yaw)
        zero, one = torch.zeros_like(yaw), torch.ones_like(yaw)
        return torch.stack(
            [c, -s, zero, x, s, c, zero, y, zero, zero, one, z, zero, zero, zero, one], dim=-1
        ).reshape(-1, 4, 4)
    raise ValueError(
        f'actor_poses must be [A, 4, 4] or [A, 4] (x, y, z, yaw), got {list(poses.shape)}'
    )


def _fibonacci_dirs(m: int) -> torch.Tensor:  # [m, 3] float64
    i = torch.arange(m, dtype=torch.float64) + 0.5
    z = 1 - 2 * i / m
    r = torch.sqrt(1 - z * z)
    phi = math.pi * (3 - math.sqrt(5)) * i
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], -1)


def sh_rotation_matrices(R: torch.Tensor, degree: int) -> torch.Tensor:
    """Matrices D [A, S, S] with sh_world = D @ sh_box for box->world rotations R [A, 3, 3].

    Exact for band-limited colour: D = pinv(Y(d)) @ Y(R^T d) over 64 fixed directions d, so
    that colour_world(d) = colour_box(R^T d).
    """
    dirs = _fibonacci_dirs(64).to(R.device)
    Y = sh_basis(dirs, degree)  # [64, S]
    pinv = torch.linalg.pinv(Y).to(R.dtype)  # [S, 64]
    rot_dirs = torch.einsum('mi,aij->amj', dirs.to(R.dtype), R)  # rows d^T R = (R^T d)^T
    return torch.einsum('sm,amt->ast', pinv, sh_basis(rot_dirs, degree))


# --- scene files (.npz) ----------------------------------------------------------------------


def save_scene(path: str | Path, scene: GaussianScene, compressed: bool = False) -> None:
    """Write a scene file (format version 1, see the module docstring)."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {}
    for name, t in zip(_FIELDS, scene.background.tensors(), strict=True):
        arrays[f'background.{name}'] = t.detach().cpu().numpy()
    if scene.actors:
        cat = GaussianSet.cat([a.gaussians for a in scene.actors])
        tensors = [t.detach().cpu().numpy() for t in cat.tensors()]
    else:
        s = scene.background.sh.shape[1]
        dt = scene.background.means.detach().cpu().numpy().dtype
        tensors = [
            np.zeros((0, 3), dt),
            np.zeros((0, 3), dt),
            np.zeros((0, 4), dt),
            np.zeros((0,), dt),
            np.zeros((0, s, 3), dt),
        ]
    for name, a in zip(_FIELDS, tensors, strict=True):
        arrays[f'actors.{name}'] = a
    counts = [len(a.gaussians) for a in scene.actors]
    arrays['actors.offsets'] = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    arrays['actors.sizes'] = np.array([a.size for a in scene.actors], dtype=np.float64).reshape(
        -1, 3
    )
    map_meta = None
    if scene.road_map is not None:
        m = scene.road_map
        arrays['map.drivable_points'] = np.concatenate(m.drivable_polygons)
        arrays['map.drivable_offsets'] = _offsets([len(p) for p in m.drivable_polygons])
        if m.lanes:
            arrays['map.lane_points'] = np.concatenate([ln.centreline for ln in m.lanes])
        else:
            arrays['map.lane_points'] = np.zeros((0, 2))
        arrays['map.lane_offsets'] = _offsets([len(ln.centreline) for ln in m.lanes])
        arrays['map.obstacles'] = np.asarray(m.obstacles)
        arrays['map.spawn_points'] = np.asarray(m.spawn_points)
        arrays['map.spawn_lane_ids'] = np.asarray(m.spawn_lane_ids)
        arrays['map.spawn_s'] = np.asarray(m.spawn_s_m)
        map_meta = {
            'lanes': [ln.to_json() for ln in m.lanes],
            'obstacle_categories': list(m.obstacle_categories),
            'raster_resolution_m': m.raster_resolution_m,
        }
    meta = {
        'format': SCENE_FORMAT,
        'version': SCENE_VERSION,
        'sh_degree': scene.background.sh_degree,
        'actors': [{'id': a.actor_id, 'category': a.category} for a in scene.actors],
        'map': map_meta,
        'metadata': scene.metadata,
    }
    arrays['meta'] = np.frombuffer(json.dumps(meta).encode('utf-8'), dtype=np.uint8)
    with path.open('wb') as f:
        (np.savez_compressed if compressed else np.savez)(f, **arrays)
    logger.debug('wrote scene %s (%d Gaussians)', path, scene.num_gaussians())


def _offsets(counts: list[int]) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


class _Reader:
    """Checked access to the arrays of one scene file (every error names the file)."""

    def __init__(self, path: Path, data: np.lib.npyio.NpzFile) -> None:
        self.path, self.data = path, data

    def fail(self, what: str) -> ValueError:
        return ValueError(f'scene file {self.path}: {what}')

    def get(self, key: str, shape: tuple[int | None, ...], kind: str) -> np.ndarray:
        if key not in self.data.files:
            raise self.fail(f'missing array {key!r}')
        try:
            a = self.data[key]
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
            raise self.fail(f'array {key!r} is unreadable ({exc})') from exc
        ok_kind = {'f': a.dtype.kind == 'f', 'i': a.dtype.kind in 'iu', 'u1': a.dtype == np.uint8}
        if not ok_kind[kind]:
            raise self.fail(f'array {key!r} has dtype {a.dtype}')
        if a.ndim != len(shape) or any(
            s is not None and s != d for s, d in zip(shape, a.shape, strict=True)
        ):
            want = ['*' if s is None else s for s in shape]
            raise self.fail(f'array {key!r} has shape {list(a.shape)}, expected {want}')
        if kind == 'f' and not np.isfinite(a).all():
            raise self.fail(f'array {key!r} has NaN/inf')
        return a

    def offsets(self, key: str, total: int) -> np.ndarray:
        o = self.get(key, (None,), 'i')
        if o.size == 0 or o[0] != 0 or o[-1] != total or (np.diff(o) < 0).any():
            raise self.fail(f'array {key!r} is not offsets 0..{total} ({o[:4].tolist()}...)')
        return o

    def gaussians(self, prefix: str, s: int, device: torch.device | str) -> GaussianSet:
        means = self.get(f'{prefix}.means', (None, 3), 'f')
        n = means.shape[0]
        parts = [
            means,
            self.get(f'{prefix}.log_scales', (n, 3), 'f'),
            self.get(f'{prefix}.quats', (n, 4), 'f'),
            self.get(f'{prefix}.opacity_logits', (n,), 'f'),
            self.get(f'{prefix}.sh', (n, s, 3), 'f'),
        ]
        if len({p.dtype for p in parts}) != 1:
            raise self.fail(f'{prefix} arrays mix dtypes {[str(p.dtype) for p in parts]}')
        return GaussianSet(*(torch.from_numpy(np.ascontiguousarray(p)).to(device) for p in parts))


ZIP_MAGIC = b'PK\x03\x04'  # every .npz (a zip archive) starts with it


def load_scene(path: str | Path, device: torch.device | str = 'cpu') -> GaussianScene:
    """Read a scene file written by `save_scene`.

    Raises:
        ValueError: naming the file, when it is missing, truncated, not a scene file, of an
            unsupported version, or has missing, misshapen or non-finite arrays.
    """
    path = Path(path)
    try:
        with open(path, 'rb') as f:
            head = f.read(4)
    except FileNotFoundError as exc:
        raise ValueError(f'scene file {path} does not exist') from exc
    except OSError as exc:
        raise ValueError(f'scene file {path} cannot be read: {exc}') from exc
    if head != ZIP_MAGIC:  # before numpy, whose message for a text file is about pickles
        raise ValueError(
            f'{path} is not a GSDrive scene file (a .npz archive written by '
            f'save_scene; it starts with {head!r})'
        )
    try:
        data = np.load(path, allow_pickle=False)
    except FileNotFoundError as exc:
        raise ValueError(f'scene file {path} does not exist') from exc
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:
        raise ValueError(
            f'scene file {path} is not a readable .npz archive (truncated or corrupt?): {exc}'
        ) from exc
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ValueError(f'scene file {path} holds a single array, not a scene archive')
    with data:
        return _read_scene(_Reader(path, data), device)


def _read_scene(r: _Reader, device: torch.device | str) -> GaussianScene:
    if 'meta' not in r.data.files:
        raise ValueError(
            f'{r.path} is not a GSDrive scene file (an .npz archive with no '
            f"'meta' array; it holds {sorted(r.data.files)[:5]})"
        )
    raw = r.get('meta', (None,), 'u1')
    try:
        meta = json.loads(raw.tobytes().decode('utf-8'))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise r.fail(f'meta is not valid JSON ({exc})') from exc
    if not isinstance(meta, dict) or meta.get('format') != SCENE_FORMAT:
        raise r.fail(f'meta.format is not {SCENE_FORMAT!r}')
    version = meta.get('version')
    if not isinstance(version, int) or not 1 <= version <= SCENE_VERSION:
        raise r.fail(f'unsupported version {version!r} (this reader knows 1..{SCENE_VERSION})')
    try:
        degree = int(meta['sh_degree'])
        s = num_sh_coeffs(degree)
        actor_meta = [(str(a['id']), str(a['category'])) for a in meta['actors']]
        map_meta = meta['map']
        metadata = dict(meta.get('metadata', {}))
    except (KeyError, TypeError, ValueError) as exc:
        raise r.fail(f'malformed meta ({type(exc).__name__}: {exc})') from exc
    background = r.gaussians('background', s, device)
    table = r.gaussians('actors', s, device)
    n_act = len(actor_meta)
    offsets = r.offsets('actors.offsets', len(table))
    if offsets.shape[0] != n_act + 1:
        raise r.fail(f'actors.offsets has {offsets.shape[0]} entries for {n_act} actors')
    sizes = r.get('actors.sizes', (n_act, 3), 'f')
    actors = []
    for i, (actor_id, category) in enumerate(actor_meta):
        a, b = int(offsets[i]), int(offsets[i + 1])
        g = GaussianSet(*(t[a:b] for t in table.tensors()))
        try:
            actors.append(ActorNode(actor_id, category, tuple(sizes[i].tolist()), g))
        except ValueError as exc:
            raise r.fail(str(exc)) from exc
    road_map = None if map_meta is None else _read_map(r, map_meta)
    try:
        return GaussianScene(background, tuple(actors), road_map, metadata)
    except ValueError as exc:
        raise r.fail(str(exc)) from exc


def _read_map(r: _Reader, map_meta: dict) -> RoadMap:
    pts = r.get('map.drivable_points', (None, 2), 'f')
    p_off = r.offsets('map.drivable_offsets', pts.shape[0])
    lane_pts = r.get('map.lane_points', (None, 2), 'f')
    l_off = r.offsets('map.lane_offsets', lane_pts.shape[0])
    try:
        lane_meta = list(map_meta['lanes'])
        categories = tuple(str(c) for c in map_meta['obstacle_categories'])
        resolution = float(map_meta['raster_resolution_m'])
        if len(lane_meta) != l_off.shape[0] - 1:
            raise ValueError(f'{len(lane_meta)} lanes in meta, {l_off.shape[0] - 1} in arrays')
        lanes = tuple(
            Lane(
                int(m['lane_id']),
                int(m['road_id']),
                lane_pts[l_off[i] : l_off[i + 1]],
                float(m['width_m']),
                int(m['left_id']),
                int(m['right_id']),
                tuple(m['successors']),
                tuple(m['predecessors']),
                bool(m['in_junction']),
                float(m['speed_limit_mps']),
            )
            for i, m in enumerate(lane_meta)
        )
        obstacles = r.get('map.obstacles', (len(categories), len(OBSTACLE_COLUMNS)), 'f')
        spawn = r.get('map.spawn_points', (None, 3), 'f')
        n_sp = spawn.shape[0]
        return RoadMap(
            tuple(pts[p_off[i] : p_off[i + 1]] for i in range(len(p_off) - 1)),
            lanes,
            obstacles,
            categories,
            spawn,
            r.get('map.spawn_lane_ids', (n_sp,), 'i'),
            r.get('map.spawn_s', (n_sp,), 'f'),
            resolution,
        )
    except (KeyError, TypeError) as exc:
        raise r.fail(f'malformed map meta ({type(exc).__name__}: {exc})') from exc
    except ValueError as exc:
        if str(exc).startswith('scene file'):
            raise
        raise r.fail(f'bad road map ({exc})') from exc
