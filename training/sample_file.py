"""IL samples in one file: the aggregated dataset that DAgger writes and `training.il` reads.

An episode MCAP labels each frame with the ego's own future, which is the expert's only when
the expert drove. DAgger's frames are driven by a mixture of the policy and the expert and
labelled by the privileged expert from each visited state (`gsdrive_sim.core.expert`), so
their labels travel with them in a sample file instead:

    save_samples('runs/dagger/data/iter_01.npz', samples)
    samples = load_sample_file('runs/dagger/data/iter_01.npz')    # list[training.data.Sample]
    python -m training.il train --train-episodes runs/dagger/data ...   # .mcap and .npz alike

Format: one uncompressed `.npz` (numpy's zip of arrays; no pickled objects), key `format` =
`gsdrive-samples-v1`. Per sample `stamp_ns`, `episode_index`, `future_xy` [N, T, 2],
`action_xy` [N, 2], `ego.<field>` and `detections.<field>` (ragged arrays as one
concatenation plus `<key>.offsets` [N + 1]; string tuples the same way); the route and the
camera rig of each episode are stored once (`route.<field>` per episode, `rig` as the
rig's JSON) with `episode` [N] indexing the episode tables (`episode_names`); images, when
present, as `images` [N, C, H, W, 3] uint8 in `camera_names` order, with each episode's
intrinsics. Fields are written from the dataclasses' own field lists, so a field added to
`Detections` or `Route` travels without a format change (a file without it loads with the
field's default).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gsdrive_msgs_py.core import CameraIntrinsics, CameraRig, Detections, EgoState, Route
from training.data import Sample

log = logging.getLogger(__name__)

FORMAT = 'gsdrive-samples-v1'
SUFFIX = '.npz'


class SampleFileError(ValueError):
    """A file that is not a readable GSDrive sample file (says which and why)."""


def _pack(prefix: str, items: Sequence[Any], out: dict[str, np.ndarray]) -> None:
    """The dataclass instances `items` (one type) as arrays `<prefix>.<field>`."""
    for f in dataclasses.fields(items[0]):
        values = [getattr(x, f.name) for x in items]
        key = f'{prefix}.{f.name}'
        first = values[0]
        if isinstance(first, np.ndarray) or first is None:
            present = np.array([v is not None for v in values])
            arrays = [np.asarray(v) for v in values if v is not None]
            if not arrays:
                out[f'{key}.present'] = present
                continue
            lengths = [a.shape[0] if a.ndim else 1 for a in arrays]
            flat = np.concatenate(
                [a.reshape(-1, *a.shape[1:]) if a.ndim else a[None] for a in arrays]
            )
            all_lengths = np.zeros(len(values), dtype=np.int64)
            all_lengths[present] = lengths
            out[key] = flat
            out[f'{key}.offsets'] = np.concatenate([[0], np.cumsum(all_lengths)])
            out[f'{key}.present'] = present
        elif isinstance(first, tuple):
            lengths = [len(v) for v in values]
            flat = [str(s) for v in values for s in v]
            out[key] = np.array(flat, dtype=np.str_) if flat else np.zeros(0, dtype='<U1')
            out[f'{key}.offsets'] = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
            out[f'{key}.tuple'] = np.array(True)
        else:
            out[key] = np.array(values)


def _unpack(cls: type, prefix: str, data: Any, n: int) -> list[Any]:
    """`_pack`'s inverse: n instances of `cls` (fields missing in the file: defaults)."""
    cols: dict[str, list[Any]] = {}
    for f in dataclasses.fields(cls):
        key = f'{prefix}.{f.name}'
        if f'{key}.tuple' in data:
            flat, off = data[key], data[f'{key}.offsets']
            cols[f.name] = [tuple(str(s) for s in flat[off[i] : off[i + 1]]) for i in range(n)]
        elif f'{key}.present' in data:
            present = data[f'{key}.present']
            if key not in data:
                cols[f.name] = [None] * n
                continue
            flat, off = data[key], data[f'{key}.offsets']
            cols[f.name] = [
                np.array(flat[off[i] : off[i + 1]]) if present[i] else None for i in range(n)
            ]
        elif key in data:
            arr = data[key]
            cols[f.name] = [arr[i].item() if arr[i].ndim == 0 else arr[i] for i in range(n)]
    return [cls(**{k: v[i] for k, v in cols.items()}) for i in range(n)]


def save_samples(path: str | Path, samples: Sequence[Sample]) -> Path:
    """Write samples to one sample file (written to a temporary name, then renamed, so an
    interrupted write never leaves a truncated file under the final name)."""
    path = Path(path)
    if path.suffix != SUFFIX:
        raise ValueError(f'a sample file must end in {SUFFIX}, got {path}')
    if not samples:
        raise ValueError(f'{path}: no samples to save')
    names = list(dict.fromkeys(s.episode for s in samples))
    index = {name: i for i, name in enumerate(names)}
    first_of = {}
    for s in samples:
        first_of.setdefault(s.episode, s)
    episodes = [first_of[n] for n in names]
    out: dict[str, np.ndarray] = {
        'format': np.array(FORMAT),
        'episode_names': np.array(names, dtype=np.str_),
        'episode': np.array([index[s.episode] for s in samples], dtype=np.int64),
        'stamp_ns': np.array([s.stamp_ns for s in samples], dtype=np.int64),
        'episode_index': np.array([s.episode_index for s in samples], dtype=np.int64),
        'future_xy': np.stack([np.asarray(s.future_xy, dtype=np.float32) for s in samples]),
        'action_xy': np.array([s.action_xy for s in samples], dtype=np.int64).reshape(-1, 2),
    }
    _pack('ego', [s.ego for s in samples], out)
    _pack('detections', [s.detections for s in samples], out)
    routes = [e.route for e in episodes]
    if any(r is None for r in routes):
        raise ValueError(f'{path}: every episode needs a route')
    _pack('route', routes, out)
    out['rig'] = np.array(
        [json.dumps(e.rig.to_dict()) if e.rig is not None else '' for e in episodes], dtype=np.str_
    )
    cams = list(samples[0].images)
    if cams:
        if any(list(s.images) != cams for s in samples):
            raise ValueError(f'{path}: samples carry different cameras')
        out['camera_names'] = np.array(cams, dtype=np.str_)
        out['images'] = np.stack([np.stack([s.images[c] for c in cams]) for s in samples])
        _pack('intrinsics', [e.intrinsics[c] for e in episodes for c in cams], out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + '.tmp' + SUFFIX)
    with open(tmp, 'wb') as fh:
        np.savez(fh, **out)
    tmp.replace(path)
    return path


def load_sample_file(path: str | Path) -> list[Sample]:
    """The samples of a sample file.

    Raises:
        SampleFileError: not a sample file, of another format version, or damaged.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise SampleFileError(f'{path}: not a readable GSDrive sample file ({exc})') from exc
    fmt = str(data.get('format', ''))
    if fmt != FORMAT:
        raise SampleFileError(f'{path}: format {fmt!r}, expected {FORMAT!r}')
    n = int(data['stamp_ns'].shape[0])
    names = [str(s) for s in data['episode_names']]
    e = len(names)
    egos = _unpack(EgoState, 'ego', data, n)
    dets = _unpack(Detections, 'detections', data, n)
    routes = _unpack(Route, 'route', data, e)
    rigs = [CameraRig.from_dict(json.loads(str(r))) if str(r) else None for r in data['rig']]
    cams = [str(c) for c in data.get('camera_names', [])]
    intr: list[dict[str, CameraIntrinsics]] = [{} for _ in range(e)]
    if cams:
        flat = _unpack(CameraIntrinsics, 'intrinsics', data, e * len(cams))
        intr = [{c: flat[i * len(cams) + j] for j, c in enumerate(cams)} for i in range(e)]
    out = []
    for i in range(n):
        k = int(data['episode'][i])
        images = {c: data['images'][i, j] for j, c in enumerate(cams)} if cams else {}
        out.append(
            Sample(
                names[k],
                int(data['stamp_ns'][i]),
                images,
                intr[k],
                rigs[k],
                dets[i],
                egos[i],
                routes[k],
                data['future_xy'][i],
                (int(data['action_xy'][i, 0]), int(data['action_xy'][i, 1])),
                int(data['episode_index'][i]),
            )
        )
    log.info('%s: %d samples of %d episodes', path, n, e)
    return out
