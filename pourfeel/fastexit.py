"""A quick interpreter exit for pourfeel's processes.

At exit CPython runs its cyclic garbage collector over every object the process still holds,
several times while it tears the modules down. A process that has imported numba, MuJoCo and
PyTorch holds about a million such objects: exiting took 0.45-0.55 s for a simulating process
and 1.1 s for one with torch here, against 0.05 s and 0.2 s with those passes skipped. A campaign,
an evaluation pool or a training pool waits for its workers to exit, and the user waits for the
command itself, so the passes are skipped in pourfeel's commands and worker processes:
:func:`register` moves every object into the collector's permanent generation (``gc.freeze``)
as the first exit handler to run.

What still happens at exit: every other exit handler (e.g. Rerun's flush), and the modules'
teardown, which frees by reference count every object that is not part of a reference cycle
(files left open are flushed and closed). What no longer happens: the finalisers of objects in
reference cycles, which CPython does not promise to run at exit either. pourfeel closes its
files, writers and pools explicitly.
"""

from __future__ import annotations

import atexit
import gc

_registered = False


def register() -> None:
    """Skip the garbage collector's passes at this process's exit (once per process)."""
    global _registered
    if not _registered:
        _registered = True
        atexit.register(gc.freeze)
