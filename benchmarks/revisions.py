"""Another git revision of this repository, unpacked for the benchmarks that time old and new
side by side (``bench_sim.py --compare``, ``bench_startup.py --compare``,
``bench_campaign.py --compare``, ``bench_training.py --baseline``), and the environment of a child
process that runs a given tree's pourfeel."""

from __future__ import annotations

import os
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


def tree_env(root: str | Path, **extra: str) -> dict[str, str]:
    """This process's environment with the pourfeel of the tree at ``root`` first on the path
    (``PYTHONPATH``; an editable install of another tree comes after it), plus ``extra``."""
    return {**os.environ, "PYTHONPATH": str(root), **extra}
