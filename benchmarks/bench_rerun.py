"""The live view's cost per control tick: a simulated pour recorded to an .rrd file against the same
pour without the view.

The same closed-loop pour (F/T feedback, 220 ml -> 120 ml at 45 ml/s, seed 0; what ``pourfeel
pour`` runs) runs ``--repeats`` times with the view and as many without, interleaved, so that a
busy machine slows both alike (the wall overhead includes opening and closing the recording).
Reported: the pour's own cost per tick without the view, the wall-clock overhead per tick (median
of the paired differences), the time spent inside the view's calls per tick (this thread only;
Rerun encodes and writes on its own threads), and the recording's size. Needs the rerun extra.

    python benchmarks/bench_rerun.py              # table
    python benchmarks/bench_rerun.py --json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pourfeel import live  # noqa: E402
from pourfeel.pour import closed_loop_pour  # noqa: E402

POUR = dict(source_ml=220.0, target_ml=120.0, speed_mlps=45.0, feedback="ft", seed=0)


class _TimedView(live.PourView):
    """A PourView that adds up the time spent in its own calls."""

    spent = 0.0

    def tick(self, *args, **kwargs) -> None:
        t0 = time.perf_counter()
        super().tick(*args, **kwargs)
        self.spent += time.perf_counter() - t0

    def end(self, *args, **kwargs) -> None:
        t0 = time.perf_counter()
        super().end(*args, **kwargs)
        self.spent += time.perf_counter() - t0


def one(path: Path | None, flush_s: float) -> tuple[float, int, float]:
    """(wall time [s], ticks, time inside the view [s]) of one pour, recorded to ``path`` or not."""
    if path is None:
        t0 = time.perf_counter()
        closed_loop_pour(**POUR)
        return time.perf_counter() - t0, 0, 0.0
    rr = live.import_rerun()
    t0 = time.perf_counter()
    rec = rr.RecordingStream(live.APPLICATION_ID)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    rec.save(path, default_blueprint=live.default_blueprint())
    view = _TimedView(rec, flush_s=flush_s)
    closed_loop_pour(**POUR, view=view)
    view.close()
    return time.perf_counter() - t0, view.ticks, view.spent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--flush-s", type=float, default=live.FLUSH_S, help="wall seconds between sends")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "pour.rrd"
        one(None, a.flush_s)  # warm up: imports, compiled models, caches
        one(path, a.flush_s)
        plain, viewed, inside = [], [], []
        ticks = 0
        for _ in range(a.repeats):
            w0, _, _ = one(None, a.flush_s)
            w1, ticks, spent = one(path, a.flush_s)  # the same pour, tick for tick
            plain.append(w0)
            viewed.append(w1)
            inside.append(spent)
        size = path.stat().st_size
    us = 1e6 / ticks
    out = {
        "ticks": ticks,
        "repeats": a.repeats,
        "flush_s": a.flush_s,
        "pour_us_per_tick": statistics.median(plain) * us,
        "overhead_us_per_tick": statistics.median(v - p for v, p in zip(viewed, plain, strict=True)) * us,
        "inside_view_us_per_tick": statistics.median(inside) * us,
        "recording_bytes": size,
    }
    if a.json:
        print(json.dumps(out, indent=2))
        return
    print(f"pour of {ticks} ticks, {a.repeats} repeats, a send every {a.flush_s:g} s")
    print(f"  the pour alone          {out['pour_us_per_tick']:8.1f} us/tick")
    print(f"  wall overhead of view   {out['overhead_us_per_tick']:8.1f} us/tick (median of paired runs)")
    print(f"  inside the view's calls {out['inside_view_us_per_tick']:8.1f} us/tick (this thread)")
    print(f"  recording               {size / 1e6:8.2f} MB")


if __name__ == "__main__":
    main()
