"""Read the nuScenes table layout (the documented schema), with references checked.

    tables = NuScenesTables('/data/nuscenes', 'v1.0-mini')
    scene = tables.scene_by_name('scene-0061')
    for sample in tables.scene_samples(scene):
        data = tables.keyframe_data(sample)          # channel -> sample_data row
        tables.file_path(data['CAM_FRONT'])          # checked to exist

Layout (https://www.nuscenes.org/nuscenes#data-format, the devkit's
docs/schema_nuscenes.md): `<dataroot>/<version>/<table>.json`, each a JSON list of records
with a unique `token`; references are `<other>_token` fields, '' meaning none (prev/next
chains); `sample_data.filename` names a file under `<dataroot>` (samples/... for
keyframes, sweeps/... otherwise). Rows are kept as the plain dicts of the JSON.

Validation: a missing or malformed table file, a row without a field this module reads,
a duplicate token, a token that names no row and a missing data file each raise
`NuScenesError` (a ValueError) naming the table, the field, the token (and the path for
files). Field presence is checked for every row at load; references are resolved, and so
checked, as they are followed (only the scene being read is walked, so a broken row of
another scene does not stop it).

Why not the official nuscenes-devkit (1.2.0): its metadata pins numpy<2 (the project runs
numpy 2.4.6), and installed without its dependencies (`pip install --no-deps`),
`from nuscenes.nuscenes import NuScenes` fails on modules the project does not have:
`sklearn` (scikit-learn; `import sklearn.metrics` at the top of nuscenes/nuscenes.py),
`pyquaternion` and `cachetools` (nuscenes.utils.geometry_utils / data_classes / map_mask);
its declared requirements add shapely~=2.0.3, descartes, pycocotools, fire and
parameterized. Its constructor also needs the attribute, visibility and map tables (and
map masks) that conversion does not use, and it asserts instead of naming what is broken.
What the importer needs is ten JSON tables and two file formats, so this reader of the
documented schema is numpy-2 clean, small, tested on a generated fixture, and says which
table, field and token is wrong.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

# The tables the importer reads, and the fields it reads of each (checked on every row).
REQUIRED_FIELDS: dict[str, tuple[str, ...]] = {
    'scene': (
        'token',
        'log_token',
        'nbr_samples',
        'first_sample_token',
        'last_sample_token',
        'name',
    ),
    'sample': ('token', 'timestamp', 'scene_token', 'prev', 'next'),
    'sample_data': (
        'token',
        'sample_token',
        'ego_pose_token',
        'calibrated_sensor_token',
        'timestamp',
        'is_key_frame',
        'filename',
        'width',
        'height',
    ),
    'calibrated_sensor': ('token', 'sensor_token', 'translation', 'rotation', 'camera_intrinsic'),
    'sensor': ('token', 'channel', 'modality'),
    'ego_pose': ('token', 'timestamp', 'translation', 'rotation'),
    'sample_annotation': (
        'token',
        'sample_token',
        'instance_token',
        'translation',
        'size',
        'rotation',
        'prev',
        'next',
    ),
    'instance': ('token', 'category_token'),
    'category': ('token', 'name'),
    'log': ('token', 'location'),
}
TABLE_NAMES: tuple[str, ...] = tuple(REQUIRED_FIELDS)


class NuScenesError(ValueError):
    """A nuScenes dataset is incomplete or inconsistent (the message names where)."""


class NuScenesTables:
    """The tables of one nuScenes version, indexed by token.

    Args:
        dataroot: Folder holding `<version>/` and the `samples/`, `sweeps/` files.
        version: Table folder name, e.g. 'v1.0-mini', 'v1.0-trainval'.

    Raises:
        NuScenesError: A table file is missing or malformed, a row lacks a field read here,
            or a token repeats.
    """

    def __init__(self, dataroot: str | Path, version: str) -> None:
        self.dataroot = Path(dataroot)
        self.version = version
        table_dir = self.dataroot / version
        if not table_dir.is_dir():
            raise NuScenesError(
                f'no nuScenes version folder {table_dir} (dataroot '
                f'{self.dataroot}, version {version!r})'
            )
        self._rows: dict[str, dict[str, dict[str, Any]]] = {
            name: self._load(name, table_dir / f'{name}.json') for name in TABLE_NAMES
        }
        self._by_sample: dict[str, dict[str, list[dict[str, Any]]]] = {}
        for table in ('sample_data', 'sample_annotation'):
            index: dict[str, list[dict[str, Any]]] = {}
            for row in self._rows[table].values():
                index.setdefault(row['sample_token'], []).append(row)
            self._by_sample[table] = index

    @staticmethod
    def _load(table: str, path: Path) -> dict[str, dict[str, Any]]:
        if not path.is_file():
            raise NuScenesError(f'nuScenes table {table!r} is missing: no file {path}')
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise NuScenesError(f'nuScenes table {table!r} is unreadable ({path}): {exc}') from exc
        if not isinstance(data, list):
            raise NuScenesError(
                f'nuScenes table {table!r} ({path}) is not a JSON list of '
                f'records but a {type(data).__name__}'
            )
        rows: dict[str, dict[str, Any]] = {}
        fields = REQUIRED_FIELDS[table]
        for i, row in enumerate(data):
            if not isinstance(row, dict):
                raise NuScenesError(
                    f'nuScenes table {table!r} ({path}): record {i} is not an object'
                )
            token = row.get('token')
            if not isinstance(token, str) or not token:
                raise NuScenesError(f'nuScenes table {table!r} ({path}): record {i} has no token')
            missing = [f for f in fields if f not in row]
            if missing:
                raise NuScenesError(
                    f'{table} token {token!r} has no field(s) {", ".join(missing)} ({path})'
                )
            if token in rows:
                raise NuScenesError(f'{table}.token {token!r} appears twice ({path})')
            rows[token] = row
        log.debug('nuScenes %s: %d %s records', path.parent.name, len(rows), table)
        return rows

    def table(self, name: str) -> dict[str, dict[str, Any]]:
        """All rows of a table, token -> record (file order)."""
        if name not in self._rows:
            raise KeyError(f'no table {name!r}; this reader loads {TABLE_NAMES}')
        return self._rows[name]

    def get(self, table: str, token: str) -> dict[str, Any]:
        """The row of `table` with `token`.

        Raises:
            NuScenesError: No such row.
        """
        row = self.table(table).get(token)
        if row is None:
            raise NuScenesError(f'{table}.token {token!r}: no such {table} record')
        return row

    def ref(self, table: str, row: dict[str, Any], field: str, target: str) -> dict[str, Any]:
        """Follow the reference `row[field]` of a `table` row into table `target`.

        Args:
            table: Table of `row` (named in errors).
            row: The referring record.
            field: Its reference field, e.g. 'scene_token'.
            target: Table the field points into.

        Returns:
            The referenced record.

        Raises:
            NuScenesError: The field is empty or names no row of `target`.
        """
        token = row.get(field)
        found = self._rows[target].get(token) if isinstance(token, str) else None
        if found is None:
            raise NuScenesError(
                f'{table}.{field} = {token!r} (in {table} {row["token"]!r}) '
                f'names no {target} record'
            )
        return found

    def optional_ref(
        self, table: str, row: dict[str, Any], field: str, target: str
    ) -> dict[str, Any] | None:
        """Like `ref`, but '' (the schema's 'none', as in prev/next) gives None."""
        if row.get(field) == '':
            return None
        return self.ref(table, row, field, target)

    def scene_by_name(self, name: str) -> dict[str, Any]:
        """The scene record called `name` (e.g. 'scene-0061').

        Raises:
            NuScenesError: No scene has that name.
        """
        for row in self._rows['scene'].values():
            if row['name'] == name:
                return row
        names = sorted(r['name'] for r in self._rows['scene'].values())
        shown = ', '.join(names[:10]) + (', ...' if len(names) > 10 else '')
        raise NuScenesError(
            f'scene.name {name!r}: no such scene in {self.version} ({len(names)} scenes: {shown})'
        )

    def scene_samples(self, scene: dict[str, Any]) -> list[dict[str, Any]]:
        """The samples of a scene in time order (its first_sample_token / next chain).

        Returns:
            The sample records, first to last.

        Raises:
            NuScenesError: A broken chain, a sample whose scene_token is not this scene,
                a chain that does not end at last_sample_token or has not nbr_samples.
        """
        samples = [self.ref('scene', scene, 'first_sample_token', 'sample')]
        seen = {samples[0]['token']}
        while True:
            sample = samples[-1]
            owner = self.ref('sample', sample, 'scene_token', 'scene')
            if owner['token'] != scene['token']:
                raise NuScenesError(
                    f'sample.scene_token = {sample["scene_token"]!r} (in '
                    f'sample {sample["token"]!r}) is not scene '
                    f'{scene["name"]!r} ({scene["token"]!r}) whose chain '
                    f'it is in'
                )
            nxt = self.optional_ref('sample', sample, 'next', 'sample')
            if nxt is None:
                break
            if nxt['token'] in seen:
                raise NuScenesError(
                    f'sample.next = {nxt["token"]!r} (in sample '
                    f'{sample["token"]!r}) loops back in scene '
                    f'{scene["name"]!r}'
                )
            seen.add(nxt['token'])
            samples.append(nxt)
        if samples[-1]['token'] != scene['last_sample_token']:
            raise NuScenesError(
                f'scene.last_sample_token = {scene["last_sample_token"]!r} '
                f'(in scene {scene["token"]!r}) is not the end of its '
                f'sample chain ({samples[-1]["token"]!r})'
            )
        if len(samples) != scene['nbr_samples']:
            raise NuScenesError(
                f'scene.nbr_samples = {scene["nbr_samples"]!r} (in scene '
                f'{scene["token"]!r}) but its sample chain has '
                f'{len(samples)} samples'
            )
        return samples

    def channel(self, sample_data: dict[str, Any]) -> str:
        """Sensor channel of a sample_data record, e.g. 'CAM_FRONT', 'LIDAR_TOP'."""
        calib = self.calibrated_sensor(sample_data)
        return self.ref('calibrated_sensor', calib, 'sensor_token', 'sensor')['channel']

    def calibrated_sensor(self, sample_data: dict[str, Any]) -> dict[str, Any]:
        """The calibrated_sensor record of a sample_data record."""
        return self.ref('sample_data', sample_data, 'calibrated_sensor_token', 'calibrated_sensor')

    def ego_pose(self, sample_data: dict[str, Any]) -> dict[str, Any]:
        """The ego_pose record of a sample_data record."""
        return self.ref('sample_data', sample_data, 'ego_pose_token', 'ego_pose')

    def keyframe_data(self, sample: dict[str, Any]) -> dict[str, dict[str, Any]]:
        """The keyframe sample_data of a sample, by channel.

        Returns:
            Channel -> sample_data record (is_key_frame true), e.g. 'CAM_FRONT' -> {...}.

        Raises:
            NuScenesError: A broken calibrated_sensor/sensor reference, or two keyframes of
                one channel in the sample.
        """
        out: dict[str, dict[str, Any]] = {}
        for row in self._by_sample['sample_data'].get(sample['token'], ()):
            if not row['is_key_frame']:
                continue
            channel = self.channel(row)
            if channel in out:
                raise NuScenesError(
                    f'sample_data.sample_token = {sample["token"]!r}: two '
                    f'{channel} keyframes ({out[channel]["token"]!r}, '
                    f'{row["token"]!r})'
                )
            out[channel] = row
        return out

    def annotations(self, sample: dict[str, Any]) -> list[dict[str, Any]]:
        """The sample_annotation records of a sample (table order)."""
        return list(self._by_sample['sample_annotation'].get(sample['token'], ()))

    def category_name(self, annotation: dict[str, Any]) -> str:
        """nuScenes category of an annotation, e.g. 'vehicle.car' (via its instance)."""
        instance = self.ref('sample_annotation', annotation, 'instance_token', 'instance')
        return self.ref('instance', instance, 'category_token', 'category')['name']

    def file_path(self, sample_data: dict[str, Any]) -> Path:
        """Path of a sample_data file under the dataroot, checked to exist.

        Raises:
            NuScenesError: The file is missing.
        """
        path = self.dataroot / sample_data['filename']
        if not path.is_file():
            raise NuScenesError(
                f'sample_data.filename = {sample_data["filename"]!r} (in '
                f'sample_data {sample_data["token"]!r}): no file {path}'
            )
        return path
