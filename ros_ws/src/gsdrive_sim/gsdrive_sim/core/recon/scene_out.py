"""A reconstructed background + actor nodes -> a GaussianScene the simulator drives.

Actors: every tracked object of the episode becomes an actor node in its box frame. Its
Gaussians are the ones fitted to its views (`actors.ActorTrack`, when the reconstruction
saw it on enough pixels), else a template asset of its category (the procedural vehicle of
the matching style, scaled to the track's box); the sim places it by the scenario's poses
at render time as it does every actor.

The scenario: an episode recorded from a procedural scenario (`EpisodeInfo.scene_id`
'procedural:<seed>') keeps that seed, so the sim draws the same map, agents and route and
the actors are that scenario's agents (sizes and categories). Any other episode (a real
drive, nuScenes) needs a scenario built from its log, which the caller attaches.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from gsdrive_msgs_py.core.mcap_io import EpisodeInfo
from gsdrive_msgs_py.core.types import Detections
from gsdrive_sim.core.gaussians import GaussianSet
from gsdrive_sim.core.procedural.assets import vehicle_asset
from gsdrive_sim.core.scene import ActorNode, GaussianScene

# Actor category -> the procedural vehicle style of its template.
TEMPLATE_STYLES = {'car': 'sedan', 'van': 'van', 'truck': 'truck', 'bus': 'bus'}


def template_actor(
    actor_id: str,
    category: str,
    size: tuple[float, float, float],
    sh_degree: int = 0,
    seed: int = 0,
    n_gaussians: int = 1200,
) -> ActorNode:
    """An actor node from the procedural asset of `category`, scaled to `size` (l, w, h).

    Means are scaled per axis; each Gaussian's scales by the geometric mean of the three
    ratios (exact for the isotropic part, close for assets near the target's shape).
    """
    style = TEMPLATE_STYLES.get(category, 'sedan')
    asset = vehicle_asset(np.random.default_rng([seed, 7]), style, n_gaussians)
    g = asset.buffer.to_gaussian_set(sh_degree, 'cpu')
    ratio = torch.tensor(size, dtype=g.means.dtype) / torch.tensor(asset.size, dtype=g.means.dtype)
    iso = math.log(float(ratio.prod()) ** (1.0 / 3.0))
    scaled = GaussianSet(g.means * ratio, g.log_scales + iso, g.quats, g.opacity_logits, g.sh)
    return ActorNode(actor_id, category, tuple(float(v) for v in size), scaled)


def track_table(
    detections: tuple[Detections, ...] | list[Detections],
) -> list[tuple[int, str, tuple[float, float, float]]]:
    """(track id, category, median box size) of every track, in ascending track id."""
    sizes: dict[int, list[np.ndarray]] = {}
    cats: dict[int, list[str]] = {}
    for det in detections:
        for i, tid in enumerate(det.track_id.tolist()):
            sizes.setdefault(tid, []).append(det.size_m[i])
            cats.setdefault(tid, []).append(det.category[i])
    out = []
    for tid in sorted(sizes):
        names, counts = np.unique(cats[tid], return_counts=True)
        size = np.median(np.stack(sizes[tid]), axis=0)
        out.append((tid, str(names[np.argmax(counts)]), tuple(float(v) for v in size)))
    return out


def procedural_seed(info: EpisodeInfo | None) -> int | None:
    """The procedural scenario seed an episode was recorded from, else None (an edited
    procedural scene, 'procedural:<seed>/edited', is not the seed's scene)."""
    if info is None or info.seed < 0 or info.scene_id != f'procedural:{info.seed}':
        return None
    return int(info.seed)


def reconstructed_scene(
    background: GaussianSet,
    info: EpisodeInfo | None,
    detections: tuple[Detections, ...] | list[Detections],
    metadata: dict | None = None,
    fitted: dict[int, GaussianSet] | None = None,
) -> GaussianScene:
    """The scene of a reconstruction (see the module docstring).

    Args:
        background: The fitted static Gaussians (world frame).
        info: The episode's metadata (its scene id and seed).
        detections: Every frame's detections (the tracks become actors when the episode is
            not procedural).
        metadata: Extra JSON metadata (the reconstruction settings and source).
        fitted: Track id -> fitted box-frame Gaussians (they replace the templates; in a
            procedural episode track id k is agent k - 1).

    Returns:
        For a procedural episode, the scene with that scenario's agents as template actors,
        its road map and its seed; otherwise the scene with one template actor per track
        ('track_<id>') and no road map (attach a scenario built from the log).
    """
    background = background.detach().to('cpu')
    meta = {'generator': 'gsdrive_sim.core.recon', **(metadata or {})}
    seed = procedural_seed(info)
    degree = background.sh_degree
    if seed is not None:
        from gsdrive_sim.core.scenario import cached_scenario

        scenario = cached_scenario(seed)
        actors = [
            template_actor(aid, cat, tuple(size), degree, i)
            for i, (aid, cat, size) in enumerate(
                zip(
                    scenario.agent_ids,
                    scenario.agent_categories,
                    scenario.agent_sizes.tolist(),
                    strict=True,
                )
            )
        ]
        for tid, g in (fitted or {}).items():
            if 1 <= tid <= len(actors):
                a = actors[tid - 1]
                actors[tid - 1] = ActorNode(a.actor_id, a.category, a.size, g.to('cpu'))
        return GaussianScene(background, tuple(actors), scenario.road_map, {**meta, 'seed': seed})
    fitted = fitted or {}
    actors = [
        ActorNode(f'track_{tid}', cat, size, fitted[tid].to('cpu'))
        if tid in fitted
        else template_actor(f'track_{tid}', cat, size, degree, tid)
        for tid, cat, size in track_table(detections)
    ]
    return GaussianScene(background, tuple(actors), None, meta)
