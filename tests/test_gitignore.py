"""What the README's commands write stays out of git: every output path they name is
ignored (the committed `reports/` excepted)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUTPUT = re.compile(
    r'(?:--out|--out-dir|--runs-dir|--logdir)\s+([A-Za-z_][\w./-]*)'
    r'|output:=([A-Za-z_][\w./-]*)'
)


def test_the_readme_output_folders_are_ignored() -> None:
    text = (ROOT / 'README.md').read_text()
    outputs = sorted({a or b for a, b in OUTPUT.findall(text)} - {'FILE'})
    outputs = [p for p in outputs if not p.startswith('reports/')]
    assert {'episodes/run1.mcap', 'runs/il_small', 'scenes/a.npz'} <= set(outputs), outputs
    inside = [p if '.' in p.rsplit('/', 1)[-1] else f'{p}/x' for p in outputs]
    out = subprocess.run(
        ['git', 'check-ignore', '--no-index', '-v', *inside],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    ignored = {line.split('\t')[-1] for line in out.stdout.splitlines()}
    assert not set(inside) - ignored, f'not ignored: {sorted(set(inside) - ignored)}'
