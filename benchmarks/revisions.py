"""Another git revision of this repository, unpacked for the benchmarks that time old and new
side by side (``bench_sim.py --compare``, ``bench_startup.py --compare``,
``bench_training.py --baseline``)."""

from __future__ import annotations

import subprocess
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def export_revision(rev: str, dest: str | Path, paths: Sequence[str] = ()) -> Path:
    """``git archive`` of revision ``rev`` of this repository (only ``paths`` where given),
    unpacked into ``dest``; SystemExit with git's message where it refuses."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", rev, *paths],
                             capture_output=True, check=False)
    if archive.returncode != 0:
        raise SystemExit(f"revision {rev}: git archive failed: {archive.stderr.decode().strip()}")
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive.stdout, check=True)
    return Path(dest)
