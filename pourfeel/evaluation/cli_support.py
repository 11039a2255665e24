"""``pourfeel evaluate``: run a protocol with every feedback source and write its outputs.

Everything a user gave is checked before the first pour: the output folder, the worker count,
the seed, the feedback sources, the models they need and the protocol. The results are written
atomically; when their folder fails anyway (a full disk), they are saved to the temporary folder
and the error names that file, so finished pours are never thrown away.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pourfeel.config import json_safe
from pourfeel.errors import ConfigError
from pourfeel.evaluation.figures import plot_trial_errors
from pourfeel.evaluation.protocols import Protocol, load_protocol
from pourfeel.evaluation.runner import _check_sources, check_workers, evaluate, trial_seed
from pourfeel.evaluation.tables import print_evaluation, table1_markdown
from pourfeel.outputs import ResultsNotWritten, atomic_write_text, check_output_dir, rescue_text
from pourfeel.pour import LEARNED, load_models_dir
from pourfeel.sim.scene import GRASP_NAMES, LOCATION_NAMES
from pourfeel.sim.world import WorldConfig

METRICS_NAME = "metrics.json"
TABLE_NAME = "table1.md"
ERRORS_FIGURE_NAME = "trial_errors.png"
EVALUATE_FILES: tuple[str, ...] = (METRICS_NAME, TABLE_NAME, ERRORS_FIGURE_NAME)
"""What ``pourfeel evaluate --out DIR`` writes into DIR."""


def check_evaluate_out(out: Path | None, option: str = "--out") -> Path | None:
    """Check, before any pour, that ``out`` can take :data:`EVALUATE_FILES` (None: no output)."""
    if out is None:
        return None
    return check_output_dir(out, option=option, files=EVALUATE_FILES)


def plan_sources(sources: Sequence[str], models: dict[str, Any] | None, sources_given: bool) -> list[str]:
    """The sources to pass on, refusing before any pour what cannot run.

    An explicitly given learned source (``sources_given``) whose estimator is missing is an
    error; with the default list it is skipped (and noted in the result). Nothing left to run is
    an error either way.
    """
    srcs = list(_check_sources(list(sources)))
    have = sorted(models or {})
    missing = [s for s in srcs if s in LEARNED and s not in have]
    if missing and sources_given:
        where = f"the models folder has {have}" if models else "no --models folder was given"
        raise ConfigError(f"--sources {','.join(missing)} need(s) a trained estimator, but {where}; "
                          "train one with `pourfeel train` and pass --models DIR")
    if not [s for s in srcs if s not in missing]:
        raise ConfigError(f"nothing to evaluate: every source in {srcs} needs a trained estimator "
                          "(give --models DIR) or add ft / analytical-fz to --sources")
    return srcs


def _write_outputs(out: Path, metrics: dict[str, Any], result: Any) -> list[Path]:
    """Write the three files of ``out``; on an OS error save the metrics elsewhere and say where."""
    text = json.dumps(json_safe(metrics), indent=2, allow_nan=False) + "\n"
    written: list[Path] = []
    try:
        written.append(atomic_write_text(out / METRICS_NAME, text))
        written.append(atomic_write_text(out / TABLE_NAME, table1_markdown(result) + "\n"))
        written.append(plot_trial_errors(result, out / ERRORS_FIGURE_NAME))
    except OSError as exc:
        where = exc.filename or out
        saved = written[0] if written else rescue_text(text, METRICS_NAME)
        keep = f"the metrics are in {saved}" if saved else "the metrics could not be saved anywhere"
        raise ResultsNotWritten(f"cannot write {where}: {exc.strerror or exc}; {keep}", saved) from None
    return written


def run_evaluate(models_dir: Path | None, protocol: str | Protocol, out: Path | None, sources: Sequence[str],
                 seed: int, workers: int, world: WorldConfig, progress: bool = True, console: Any = None,
                 *, sources_given: bool = True, controller: Any = None, live: Any = None) -> dict[str, Any]:
    """Evaluate, print Table I (when ``console`` is given), write ``metrics.json``, ``table1.md``
    and a per-trial error chart under ``out``; return the metrics.

    ``sources_given``: the user named ``sources`` (a learned one without its model is then an
    error rather than a skip). ``live``: a :class:`~pourfeel.live.LiveTarget` every pour is
    streamed to (its viewer started here, after the checks, before the first pour).

    Raises:
        OutputError: ``out`` cannot take the files (before any pour).
        ResultsNotWritten: writing failed after the pours; the message and ``.saved`` name where
            the metrics were saved instead.
        ConfigError: a bad worker count, seed, source list or protocol (before any pour).
    """
    check_workers(workers, "--workers")
    trial_seed(seed, 0)
    check_evaluate_out(out)
    srcs = list(_check_sources(list(sources)))
    proto = protocol if isinstance(protocol, Protocol) else load_protocol(protocol, LOCATION_NAMES, GRASP_NAMES)
    models = load_models_dir(models_dir) if models_dir is not None else None
    srcs = plan_sources(srcs, models, sources_given)
    if live is not None:
        live.start()
    result = evaluate(models, proto, world, sources=srcs, seed=seed, progress=progress, workers=workers,
                      controller=controller, live=live)
    metrics = result.to_json()
    if console is not None:
        print_evaluation(result, console=console)
    if out is not None:
        written = _write_outputs(out, metrics, result)
        if console is not None:
            console.print(f"wrote {', '.join(str(p) for p in written)}", markup=False, highlight=False)
    return metrics
