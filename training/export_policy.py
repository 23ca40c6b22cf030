"""Export a trained checkpoint as the policy that ships with `gsdrive_policy`.

    python -m training.export_policy --checkpoint runs/il_small/last.pt \
        --out ros_ws/src/gsdrive_policy/models/il_small.pt --notes "..."

Writes the weights in float16 without the optimiser state (the file a user installs), and
into its metadata: the source checkpoint's step, sha256 and training arguments, and the
float32 network's outputs on a seeded synthetic observation (`reference_outputs`), so a
test can check that the float16 file infers what the float32 network did. A
`<out>.sha256` file (sha256sum format) is written beside it.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

from gsdrive_policy.core.checkpoint import load_checkpoint, save_checkpoint
from gsdrive_policy.core.observation import synthetic_observation
from gsdrive_policy.core.policy import GSDrivePolicy

log = logging.getLogger('training.export_policy')

REFERENCE_SEED = 1234
REFERENCE_BATCH = 4
REFERENCE_AGENTS = 5


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open('rb') as f:
        for chunk in iter(lambda: f.read(1 << 20), b''):
            digest.update(chunk)
    return digest.hexdigest()


def reference_outputs(policy: GSDrivePolicy) -> dict[str, list]:
    """The network's greedy outputs on the seeded synthetic observation (plain lists)."""
    g = torch.Generator().manual_seed(REFERENCE_SEED)
    obs = synthetic_observation(policy.cfg, REFERENCE_BATCH, REFERENCE_AGENTS, g)
    out = policy.eval().act(obs)
    return {
        'trajectories': out.trajectories.tolist(),
        'mode_probs': out.mode_probs.tolist(),
        'logits_x': out.logits_x.tolist(),
        'logits_y': out.logits_y.tolist(),
        'waypoint': out.waypoint.tolist(),
    }


@dataclass(frozen=True)
class Args:
    """Export a checkpoint as the shipped default policy."""

    checkpoint: Path
    """The trained checkpoint (with or without optimiser state)."""
    out: Path
    """Where the exported file goes (the package's models/ folder for the default)."""
    notes: str = ''
    """Free text stored in the metadata (e.g. the report that measured it)."""


def export(args: Args) -> dict:
    ck = load_checkpoint(args.checkpoint)
    meta = {
        'source_checkpoint': str(args.checkpoint),
        'source_step': ck.step,
        'source_sha256': sha256_of(args.checkpoint),
        'train_args': ck.metadata.get('args', {}),
        'notes': args.notes,
        # what else the trainer stored (a DAgger iteration, its samples and beta)
        'source_metadata': {k: v for k, v in ck.metadata.items() if k != 'args'},
        'weights_dtype': 'float16',
        'reference_seed': REFERENCE_SEED,
        'reference_batch': REFERENCE_BATCH,
        'reference_agents': REFERENCE_AGENTS,
        'reference_outputs': reference_outputs(ck.policy),
    }
    save_checkpoint(args.out, ck.policy, ck.step, ck.rig, None, meta, weights_dtype=torch.float16)
    digest = sha256_of(args.out)
    args.out.with_name(args.out.name + '.sha256').write_text(f'{digest}  {args.out.name}\n')
    size_mb = args.out.stat().st_size / 1e6
    log.info('%s: %.1f MB, sha256 %s', args.out, size_mb, digest)
    return {'out': str(args.out), 'size_mb': round(size_mb, 2), 'sha256': digest}


def main() -> None:
    logging.basicConfig(level=logging.INFO, format='%(message)s')
    print(json.dumps(export(tyro.cli(Args)), indent=1))  # noqa: T201 (CLI output)


if __name__ == '__main__':
    main()
