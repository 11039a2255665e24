"""A hostile user at the command line: nothing typed crashes pourfeel, hangs it or loses work.

Generated command lines (hypothesis) for every command: random values and types for the numeric
options, contradictory option pairs, bad output places. Each must end in success, or in exit 2
with exactly one ``error:`` line on stderr, no traceback and nothing run (the long work is
replaced by recording fakes, so "nothing run" is observable and a valid line stays fast); with
``--json`` stdout must parse as JSON either way. Files that existed before a refused command are
unchanged afterwards and no temporary files are left behind.

Run with ``-s`` to see the counts (cases, clear errors, tracebacks, data lost); every case has
returned when the module ends (no hang), there is no per-case timer.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

import pourfeel.data.collect as collect_mod  # noqa: E402
import pourfeel.estimators.pipeline as pipeline_mod  # noqa: E402
import pourfeel.evaluation.cli_support as cli_support  # noqa: E402
import pourfeel.evaluation.figures as figures_mod  # noqa: E402
import pourfeel.evaluation.reproduce as reproduce_mod  # noqa: E402
import pourfeel.pour as pour_mod  # noqa: E402
from pourfeel.cli import app  # noqa: E402
from pourfeel.evaluation.runner import EvaluationResult, SourceResult, TrialOutcome  # noqa: E402
from pourfeel.outputs import atomic_write_text  # noqa: E402

runner = CliRunner()
COUNTS: Counter[str] = Counter()
SETTINGS = settings(max_examples=50, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@pytest.fixture(scope="module", autouse=True)
def _report_counts():
    yield
    if COUNTS:
        print("\nCLI robustness: " + ", ".join(f"{k} {COUNTS[k]}" for k in
                                                 ("cases", "success", "clear errors", "run failed",
                                                  "tracebacks", "data lost")))
        print("per command: " + ", ".join(f"{k}: {v}" for k, v in sorted(COUNTS.items()) if " exit " in k))


# ------------------------------------------------------------------------------------- fakes


class Calls:
    """What the fakes were asked to do."""

    def __init__(self) -> None:
        self.log: list[tuple[str, dict[str, Any]]] = []

    def add(self, name: str, **kw: Any) -> None:
        self.log.append((name, kw))


def _pour_result(**kw: Any) -> pour_mod.PourResult:
    target = kw.get("target_ml")
    return pour_mod.PourResult(target_ml=target, poured_ml=100.0, error_ml=None if target is None else 100.0 - target,
                               spilled_ml=0.0, remaining_ml=kw["source_ml"] - 100.0, all_poured=False,
                               onset_angle_deg=50.0, duration_s=5.0, sim_time_s=9.0, wall_time_s=0.1,
                               outcome="target_reached" if target is not None else "max_tilt_reached",
                               feedback=kw.get("feedback", "open-loop"), source_ml=kw["source_ml"])


def _fake_evaluation(models: Any, protocol: Any, world: Any, sources: Any = (), seed: int = 0,
                     progress: bool = True, workers: int = 1, **kw: Any) -> EvaluationResult:
    out = {s: SourceResult(s, tuple(TrialOutcome(t.name, i, 1.0, False, "target_reached", 0.0, t.target_ml + 1.0,
                                                 t.target_ml, t.source_ml, 5.0, 0.1, 7)
                                    for i, t in enumerate(protocol.trials)))
           for s in sources if s in ("ft", "analytical-fz") or (models and s in models)}
    return EvaluationResult(protocol.name, out, {}, tuple(t.name for t in protocol.trials), seed, 0.1, workers)


def _fake_figure(result: Any, path: Any, *a: Any, **k: Any) -> Path:
    return atomic_write_text(path, "figure")


@pytest.fixture
def fakes(monkeypatch) -> Calls:
    """Replace every long piece of work with a recording fake that returns at once."""
    calls = Calls()

    def closed(world=None, **kw):
        calls.add("closed_loop_pour", **kw)
        return _pour_result(**kw)

    def opened(world=None, **kw):
        calls.add("open_loop_pour", **kw)
        return _pour_result(**kw)

    def collect(out_dir, params, world=None, workers=None, progress=True, **kw):
        calls.add("collect", out=out_dir, trials=params.trials, seed=params.seed, workers=workers)
        failed = [SimpleNamespace(index=0)] if params.seed % 2 else []
        return SimpleNamespace(failed=failed, planned=params.trials,
                               to_dict=lambda: {"out_dir": str(out_dir), "planned": params.trials,
                                                "failed": [{"index": 0, "error": "x"}] if failed else []})

    def train_all(data, out, kinds, *, epochs=2000, seed=0, progress=True, **kw):
        calls.add("train_all", data=data, out=out, kinds=list(kinds), epochs=epochs, seed=seed)
        return {"dataset": str(data), "models": str(out), "estimators": {k: {} for k in kinds}}

    def evaluate(*a, **kw):
        calls.add("evaluate", workers=kw.get("workers"), seed=kw.get("seed"))
        return _fake_evaluation(*a, **kw)

    def reproduce(out, quick=False, world=None, workers=None, progress=True, **kw):
        calls.add("reproduce", out=out, workers=workers)
        return {"paths": {"report": str(Path(out) / "report.md")}, "elapsed_s": 1.0, "mode": "quick",
                "sources": {}}

    monkeypatch.setattr(pour_mod, "closed_loop_pour", closed)
    monkeypatch.setattr(pour_mod, "open_loop_pour", opened)
    monkeypatch.setattr(figures_mod, "plot_pour", _fake_figure)
    monkeypatch.setattr(collect_mod, "collect", collect)
    monkeypatch.setattr(pipeline_mod, "train_all", train_all)
    monkeypatch.setattr(cli_support, "evaluate", evaluate)
    monkeypatch.setattr(cli_support, "plot_trial_errors", _fake_figure)
    monkeypatch.setattr(reproduce_mod, "reproduce", reproduce)
    return calls


# ------------------------------------------------------------------------------- workspace


def _snapshot(root: Path) -> dict[str, str]:
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture
def ws(tmp_path, monkeypatch) -> Path:
    """A workspace holding earlier results a refused command must not touch; also the current
    folder, so that anything written relative to it (an empty path is ".") is seen."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("precious\n")
    (tmp_path / "runs" / "eval").mkdir(parents=True)
    (tmp_path / "runs" / "eval" / "metrics.json").write_text('{"earlier": "results"}\n')
    (tmp_path / "runs" / "clash").mkdir(parents=True)
    (tmp_path / "runs" / "clash" / "metrics.json").mkdir()  # a folder where a file goes
    (tmp_path / "runs" / "clash" / "models").write_text("a file where a folder goes\n")
    (tmp_path / "runs" / "clash" / "proprioceptive").write_text("a file where a model folder goes\n")
    (tmp_path / "models").mkdir()
    (tmp_path / "dir.png").mkdir()
    return tmp_path


def _place(ws: Path, kind: str) -> str:
    """An output place of the given kind inside the workspace."""
    return {
        "new": str(ws / "out" / "deeper" / "x.png"),
        "existing-dir": str(ws / "runs" / "eval"),
        "file": str(ws / "afile"),
        "under-file": str(ws / "afile" / "x.png"),
        "dir-named-png": str(ws / "dir.png"),
        "clash": str(ws / "runs" / "clash"),
        "wrong-ext": str(ws / "x.txt"),
        "no-ext": str(ws / "plot"),
        "unwritable": "/proc/pourfeel-test/x.png",
        "empty": "",
    }[kind]


PLACES = st.sampled_from(["new", "existing-dir", "file", "under-file", "dir-named-png", "clash", "wrong-ext",
                          "no-ext", "unwritable", "empty"])


# ------------------------------------------------------------------------------ the property


def _number_text(draw_value: Any) -> str:
    if isinstance(draw_value, float):
        return repr(draw_value) if math.isfinite(draw_value) else str(draw_value)
    return str(draw_value)


NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(min_value=-1000, max_value=1000),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from(["abc", "", "1e999", "-0", "0x10", "1,5", "nan", "-inf", "12ml", " 3 ", "--json"]),
).map(_number_text)

SMALL = st.one_of(st.integers(-5, 600), st.floats(-10, 600).map(lambda v: f"{v:.3f}"), NUMBERS.map(str))

PLAUSIBLE = {  # values inside (or at the edge of) each option's valid range, so that lines also succeed
    "--source-ml": st.floats(1, 502), "--target-ml": st.floats(0.5, 250), "--speed-mlps": st.floats(1, 509.7),
    "--kp": st.floats(0, 20), "--ki": st.floats(0, 20), "--kd": st.floats(0, 2), "--seed": st.integers(0, 2**63 - 1),
    "--tilt-speed-dps": st.floats(0.1, 70), "--max-tilt-deg": st.floats(0.5, 150), "--pour-ml": st.floats(1, 250),
    "--receiver-xy": st.floats(-1, 1), "--trials": st.integers(1, 1_000_000), "--workers": st.integers(1, 8),
    "--epochs": st.integers(1, 10_000_000),
}


def value(draw, opt: str) -> str:
    """Half the time a plausible value of ``opt``, otherwise anything."""
    if opt in PLAUSIBLE and draw(st.booleans()):
        return str(draw(PLAUSIBLE[opt]))
    return draw(SMALL)


def check(ws: Path, calls: Calls, args: list[str]) -> int:
    """Run ``pourfeel args`` and assert the contract; return the exit code."""
    before = _snapshot(ws)
    n_calls = len(calls.log)
    res = runner.invoke(app, args)
    COUNTS["cases"] += 1
    COUNTS[f"{args[0] if args else ''} exit {res.exit_code}"] += 1
    out, err = res.stdout, res.stderr
    tb = "Traceback" in out or "Traceback" in err or (res.exception is not None and not isinstance(res.exception, SystemExit))
    if tb:
        COUNTS["tracebacks"] += 1
    assert not tb, f"{args}: uncaught {res.exception!r}\n{out}\n{err}"
    assert res.exit_code in (0, 1, 2), (args, res.exit_code, out, err)
    as_json = "--json" in args
    if as_json and "--help" not in args:
        try:
            doc = json.loads(out)
        except json.JSONDecodeError:
            pytest.fail(f"{args}: --json stdout is not JSON:\n{out!r}\nstderr: {err!r}")
        if res.exit_code != 0:
            assert doc["exit_code"] == res.exit_code and isinstance(doc["error"], str) and doc["error"]
    if res.exit_code == 2:
        COUNTS["clear errors"] += 1
        lines = [line for line in err.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: "), f"{args}: stderr is not one error line: {err!r}"
        assert len(calls.log) == n_calls, f"{args}: refused, but the work ran: {calls.log[n_calls:]}"
        after = _snapshot(ws)
        lost = {k for k in before if after.get(k) != before[k]}
        if lost or set(after) - set(before):
            COUNTS["data lost"] += 1
        assert not lost, f"{args}: a refused command changed {lost}"
        assert set(after) == set(before), f"{args}: a refused command left {set(after) - set(before)}"
    elif res.exit_code == 1:
        COUNTS["run failed"] += 1
        assert [line for line in err.splitlines() if line.startswith("error: ")], (args, err)
    else:
        COUNTS["success"] += 1
    assert not [p for p in ws.rglob("*.part*")], f"{args}: temporary files left behind"
    return res.exit_code


@st.composite
def pour_lines(draw) -> list[str]:
    args = ["pour"]
    open_loop = draw(st.booleans())
    if open_loop:
        args.append("--open-loop")
    pool = ["--source-ml", "--target-ml", "--speed-mlps", "--kp", "--ki", "--kd", "--seed", "--tilt-speed-dps",
            "--max-tilt-deg", "--pour-ml", "--receiver-xy"]
    for opt in draw(st.lists(st.sampled_from(pool), max_size=4, unique=True)):
        args += [opt, value(draw, opt)]
    if not open_loop and "--target-ml" not in args and draw(st.booleans()):
        args += ["--target-ml", value(draw, "--target-ml")]
    if draw(st.booleans()):
        args += ["--location", draw(st.sampled_from(["trained", "novel_left", "moon"]))]
    if draw(st.booleans()):
        args += ["--feedback", draw(st.sampled_from(["ft", "analytical-fz", "tactile", "sonar"]))]
    if draw(st.integers(0, 3)) == 0:
        args += ["--plot", draw(PLACES)]
    if draw(st.integers(0, 4)) == 0:
        args += ["--arm", draw(st.sampled_from(["gen3", "fr3", "moon", ""]))]
    if draw(st.booleans()):
        args.append("--json")
    return args


def _fill_places(ws: Path, args: list[str]) -> list[str]:
    out = list(args)
    for i, a in enumerate(out[:-1]):
        if a in ("--plot", "--out", "--data", "--models") and out[i + 1] in (
                "new", "existing-dir", "file", "under-file", "dir-named-png", "clash", "wrong-ext", "no-ext",
                "unwritable", "empty"):
            place = _place(ws, out[i + 1])
            out[i + 1] = place if a == "--plot" else place.removesuffix(".png")
    return out


@settings(SETTINGS, max_examples=100)
@given(line=pour_lines())
def test_pour_command_lines(ws, fakes, line):
    args = _fill_places(ws, line)
    code = check(ws, fakes, args)
    if code == 0:
        name, kw = fakes.log[-1]
        assert name == ("open_loop_pour" if "--open-loop" in args else "closed_loop_pour")
        assert 0 < kw["source_ml"] <= 503.0 and 0 <= kw["seed"] < 2**63
        if name == "closed_loop_pour":
            assert 0 < kw["target_ml"] <= kw["source_ml"] and 1.0 <= kw["speed_mlps"] <= 509.7
        else:
            assert 0.1 <= kw["tilt_speed_dps"] <= 70.0
            assert kw["max_tilt_deg"] is None or kw["pour_ml"] is None


@st.composite
def collect_lines(draw) -> list[str]:
    args = ["collect", "--out", draw(PLACES)]
    for opt in draw(st.lists(st.sampled_from(["--trials", "--workers", "--seed"]), max_size=3, unique=True)):
        args += [opt, value(draw, opt)]
    if draw(st.booleans()):
        args.append("--json")
    return args


@SETTINGS
@given(line=collect_lines())
def test_collect_command_lines(ws, fakes, line):
    args = _fill_places(ws, line)
    code = check(ws, fakes, args)
    if code in (0, 1):
        kw = fakes.log[-1][1]
        assert 1 <= kw["trials"] <= 1_000_000 and kw["seed"] >= 0
        assert kw["workers"] is None or 1 <= kw["workers"] <= 4 * len(os.sched_getaffinity(0))
        assert code == (1 if kw["seed"] % 2 else 0)  # the fake fails a trial on odd seeds


@st.composite
def train_lines(draw) -> list[str]:
    args = ["train", "--data", str(draw(st.sampled_from(["ds", "nope"]))), "--out", draw(PLACES)]
    for opt in draw(st.lists(st.sampled_from(["--epochs", "--seed"]), max_size=2, unique=True)):
        args += [opt, value(draw, opt)]
    if draw(st.booleans()):
        args += ["--estimators", draw(st.sampled_from(["proprioceptive", "tactile,multimodal", "", "foo",
                                                       "tactile,tactile", ",,"]))]
    if draw(st.booleans()):
        args.append("--json")
    return args


@SETTINGS
@given(line=train_lines())
def test_train_command_lines(ws, fakes, line):
    code = check(ws, fakes, _fill_places(ws, line))
    if code == 0:
        kw = fakes.log[-1][1]
        assert kw["kinds"] and 1 <= kw["epochs"] and kw["seed"] >= 0


@st.composite
def evaluate_lines(draw) -> list[str]:
    args = ["evaluate", "--protocol", draw(st.sampled_from(["table2", "novel-grasps", "nope", ""]))]
    if draw(st.booleans()):
        args += ["--out", draw(PLACES)]
    if draw(st.booleans()):
        args += ["--sources", draw(st.sampled_from(["ft", "ft,analytical-fz", "tactile", "ft,ft", "", "sonar"]))]
    for opt in draw(st.lists(st.sampled_from(["--workers", "--seed"]), max_size=2, unique=True)):
        args += [opt, value(draw, opt)]
    if draw(st.integers(0, 4)) == 0:
        args += ["--arm", draw(st.sampled_from(["gen3", "fr3", "moon"]))]
    if draw(st.booleans()):
        args.append("--json")
    return args


@SETTINGS
@given(line=evaluate_lines())
def test_evaluate_command_lines(ws, fakes, line):
    args = _fill_places(ws, line)
    code = check(ws, fakes, args)
    if code == 0 and "--out" in args:
        out = Path(args[args.index("--out") + 1])
        doc = json.loads((out / "metrics.json").read_text())
        assert set(doc) >= {"protocol", "sources", "skipped"}


@st.composite
def reproduce_lines(draw) -> list[str]:
    args = ["reproduce", "--out", draw(PLACES)]
    if draw(st.booleans()):
        args += ["--workers", value(draw, "--workers")]
    if draw(st.booleans()):
        args.append("--quick")
    if draw(st.booleans()):
        args.append("--json")
    return args


@SETTINGS
@given(line=reproduce_lines())
def test_reproduce_command_lines(ws, fakes, line):
    check(ws, fakes, _fill_places(ws, line))


@st.composite
def other_lines(draw) -> list[str]:
    kind = draw(st.sampled_from(["info", "export", "dataset", "junk"]))
    if kind == "info":
        return ["world", "info", "--world", draw(st.sampled_from(["afile", "nope.toml", "models", ""])), "--json"]
    if kind == "export":
        return ["world", "export-mjcf", draw(PLACES)]
    if kind == "dataset":
        return ["dataset", "info", draw(st.sampled_from(["afile", "models", "nope", ""])),
                *draw(st.sampled_from([[], ["--json"]]))]
    words = st.sampled_from(["pour", "collect", "train", "evaluate", "reproduce", "world", "dataset", "--json",
                             "--seed", "--out", "--nope", "-x", "--target-ml", "5", "abc", "--workers", "--help"])
    return draw(st.lists(words, min_size=1, max_size=6))


@SETTINGS
@given(line=other_lines())
def test_other_command_lines(ws, fakes, line, monkeypatch):
    monkeypatch.chdir(ws)
    args = [a if a not in ("afile", "models") else str(ws / a) for a in _fill_places(ws, line)]
    if args[:2] == ["world", "export-mjcf"] and args[2:] and args[2].endswith(".png"):
        args[2] = args[2][:-4] + ".xml"
    check(ws, fakes, args)


# ------------------------------------------------------------------------- specific classes


def run(*args: str):
    return runner.invoke(app, list(args))


def test_help_shows_units_in_brackets():
    res = run("pour", "--help")
    assert res.exit_code == 0
    text = " ".join(res.stdout.split())
    for unit in ("[ml]", "[ml/s]", "[deg/s]", "[deg]", "[(rad/s)/N]", "[m]"):
        assert unit in text, unit


def test_every_bracket_in_every_help_text_is_shown():
    import typer.main

    group = typer.main.get_command(app)

    def walk(cmd, path):
        if hasattr(cmd, "commands"):
            for name, sub in cmd.commands.items():
                yield from walk(sub, [*path, name])
        else:
            yield cmd, path

    for cmd, path in walk(group, []):
        text = " ".join(run(*path, "--help").stdout.split())
        for p in cmd.params:
            for chunk in (getattr(p, "help", None) or "").split("[")[1:]:
                unit = "[" + chunk.split("]")[0] + "]"
                assert unit in text, (path, p.name, unit)


def test_error_lines_are_one_line_when_piped(tmp_path):
    """A long message through a pipe and a narrow terminal setting stays on one line."""
    deep = tmp_path / "afile"
    deep.write_text("x")
    target = deep / ("very_long_folder_name_" * 6) / "plot.png"
    env = {**os.environ, "COLUMNS": "40"}
    proc = subprocess.run([sys.executable, "-m", "pourfeel.cli", "pour", "--target-ml", "100", "--plot", str(target)],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("error: ")
    assert len(proc.stderr) > 120 and "is a file, not a folder" in proc.stderr


def test_usage_errors_are_one_line_and_json_with_json():
    res = run("pour", "--seed", "abc", "--json")
    assert res.exit_code == 2
    assert json.loads(res.stdout)["exit_code"] == 2 and "--seed" in json.loads(res.stdout)["error"]
    assert res.stderr.count("\n") == 1 and res.stderr.startswith("error: ")
    res = run("evaluate", "--no-such-option")
    assert res.exit_code == 2 and res.stderr.count("\n") == 1 and "--no-such-option" in res.stderr


@pytest.mark.parametrize("args, words", [
    (["pour", "--seed", "-1", "--target-ml", "100"], ["--seed", "0 .."]),
    (["pour", "--target-ml", "100", "--speed-mlps", "0"], ["--speed-mlps", "509.7"]),
    (["pour", "--target-ml", "100", "--speed-mlps", "nan"], ["--speed-mlps", "finite"]),
    (["pour", "--target-ml", "100", "--speed-mlps", "1e6"], ["--speed-mlps", "509.7"]),
    (["pour", "--target-ml", "300"], ["more than the source holds"]),
    (["pour", "--target-ml", "-3"], ["--target-ml"]),
    (["pour", "--source-ml", "0", "--target-ml", "1"], ["--source-ml"]),
    (["pour", "--source-ml", "900", "--target-ml", "1"], ["--source-ml", "502.6"]),
    (["pour", "--open-loop", "--tilt-speed-dps", "80"], ["--tilt-speed-dps", "70"]),
    (["pour", "--open-loop", "--max-tilt-deg", "40", "--pour-ml", "20"], ["--max-tilt-deg", "--pour-ml"]),
    (["pour", "--open-loop", "--kp", "0.3"], ["--kp", "--open-loop"]),
    (["pour", "--open-loop", "--target-ml", "100"], ["--target-ml", "--open-loop"]),
    (["pour", "--target-ml", "100", "--max-tilt-deg", "40"], ["--max-tilt-deg", "--open-loop"]),
    (["pour", "--target-ml", "100", "--location", "novel_left", "--receiver-xy", "0.5", "--receiver-xy", "0.1"],
     ["--location", "--receiver-xy"]),
    (["pour", "--target-ml", "100", "--receiver-xy", "0.5"], ["--receiver-xy", "two numbers"]),
    (["pour", "--target-ml", "100", "--kd", "5"], ["--kd", "[0, 2]"]),
    (["reproduce", "--workers", "0"], ["--workers", "1 .."]),
    (["evaluate", "--workers", "-2"], ["--workers", "1 .."]),
    (["collect", "--out", "x", "--workers", "0"], ["--workers", "1 .."]),
    (["collect", "--out", "x", "--trials", "0"], ["--trials", "1 .."]),
    (["train", "--data", "x", "--out", "y", "--epochs", "0"], ["--epochs"]),
    (["train", "--data", "x", "--out", "y", "--workers", "0"], ["--workers", "1 .."]),
    (["evaluate", "--sources", "tactile"], ["--models"]),
    (["train", "--data", "ds", "--out", "ds"], ["--out", "dataset folder"]),
    (["train", "--data", "ds", "--out", "ds/models"], ["--out", "dataset folder"]),
])
def test_bad_numbers_and_contradictions_are_refused_before_work(fakes, args, words):
    res = run(*args)
    assert res.exit_code == 2, res.output
    assert res.stderr.count("\n") == 1 and res.stderr.startswith("error: ")
    for w in words:
        assert w in res.stderr, (w, res.stderr)
    assert fakes.log == []


def test_output_places_are_checked_before_the_work(ws, fakes):
    for args in (["pour", "--target-ml", "100", "--plot", str(ws / "afile" / "p.png")],
                 ["pour", "--target-ml", "100", "--plot", str(ws / "dir.png")],
                 ["pour", "--target-ml", "100", "--plot", str(ws / "p.txt")],
                 ["pour", "--target-ml", "100", "--plot", "/proc/pourfeel-test/p.png"],
                 ["evaluate", "--sources", "ft", "--out", str(ws / "afile")],
                 ["evaluate", "--sources", "ft", "--out", str(ws / "runs" / "clash")],
                 ["train", "--data", "d", "--out", str(ws / "afile")],
                 ["train", "--data", "d", "--out", str(ws / "runs" / "clash"), "--estimators", "proprioceptive"],
                 ["collect", "--out", str(ws / "afile" / "ds")],
                 ["reproduce", "--out", "/proc/pourfeel-test"],
                 ["reproduce", "--out", str(ws / "runs" / "clash")],
                 ["world", "export-mjcf", str(ws / "dir.png")]):
        res = run(*args)
        assert res.exit_code == 2 and res.stderr.startswith("error: ") and res.stderr.count("\n") == 1, (args, res.output)
    assert fakes.log == []


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_folder_is_refused_before_the_work(tmp_path, fakes):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        res = run("pour", "--target-ml", "100", "--plot", str(ro / "p.png"))
        assert res.exit_code == 2 and "cannot write in" in res.stderr
        assert fakes.log == []
    finally:
        ro.chmod(0o755)


def test_plot_is_written_to_exactly_the_named_path(tmp_path):
    from tests.evaluation.test_eval_figures import fake_pour

    for name in ("p.png", "p.svg", "p.PDF"):
        path = figures_mod.plot_pour(fake_pour(), tmp_path / "sub" / name)
        assert path == tmp_path / "sub" / name and path.stat().st_size > 1000
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["p.PDF", "p.png", "p.svg"]


def test_a_failed_atomic_write_keeps_the_old_file(tmp_path, monkeypatch):
    from pourfeel import outputs

    target = tmp_path / "metrics.json"
    target.write_text("old\n")

    def boom(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(outputs.os, "replace", boom)
    with pytest.raises(OSError):
        outputs.atomic_write_text(target, "new\n")
    assert target.read_text() == "old\n" and list(tmp_path.iterdir()) == [target]


def test_evaluate_results_are_rescued_when_their_folder_fails(tmp_path, fakes, monkeypatch):
    real = cli_support.atomic_write_text

    def failing(path, text):
        if Path(path).name == "table1.md":
            raise OSError(28, "No space left on device", str(path))
        return real(path, text)

    monkeypatch.setattr(cli_support, "atomic_write_text", failing)
    res = run("evaluate", "--sources", "ft", "--protocol", "novel-grasps", "--out", str(tmp_path / "ev"), "--json")
    assert res.exit_code == 1 and "No space left" in res.stderr
    assert json.loads(res.stdout)["exit_code"] == 1
    assert json.loads((tmp_path / "ev" / "metrics.json").read_text())["sources"]["ft"]["n"] == 8
    assert "the metrics are in" in res.stderr

    def failing_all(path, text):
        raise OSError(28, "No space left on device", str(path))

    monkeypatch.setattr(cli_support, "atomic_write_text", failing_all)
    res = run("evaluate", "--sources", "ft", "--protocol", "novel-grasps", "--out", str(tmp_path / "ev2"))
    saved = Path(res.stderr.split("the metrics are in ")[1].strip())
    try:
        assert json.loads(saved.read_text())["sources"]["ft"]["n"] == 8
    finally:
        saved.unlink()


# --------------------------------------------------------------- real runs (tiny, seconds)


@pytest.fixture
def tiny_receiver_world(tmp_path) -> Path:
    """A world whose receiver holds 85 ml: the campaign's and the protocol's targets are refused."""
    w = tmp_path / "small_receiver.toml"
    w.write_text("[cell.receiver]\ninner_height = 0.03\ninner_radius = 0.03\n")
    return w


def test_collect_json_stays_json_when_trials_fail(tmp_path, tiny_receiver_world):
    res = run("collect", "--out", str(tmp_path / "ds"), "--trials", "2", "--workers", "1", "--world",
              str(tiny_receiver_world), "--json")
    assert res.exit_code == 1, res.output
    doc = json.loads(res.stdout)
    assert doc["exit_code"] == 1 and "2 of 2 trials failed" in doc["error"]
    assert [f["index"] for f in doc["result"]["failed"]] == [0, 1]
    assert res.stderr.count("\n") == 1


def test_evaluate_exits_nonzero_when_pours_fail_and_keeps_the_results(tmp_path, tiny_receiver_world):
    proto = tmp_path / "p.toml"
    proto.write_text('[[trial]]\nname = "big"\nspeed_mlps = 45\nsource_ml = 220\ntarget_ml = 120\n')
    out = tmp_path / "ev"
    res = run("evaluate", "--protocol", str(proto), "--sources", "ft", "--world", str(tiny_receiver_world),
              "--out", str(out), "--json")
    assert res.exit_code == 1, res.output
    doc = json.loads(res.stdout)
    assert doc["exit_code"] == 1 and doc["result"]["sources"]["ft"]["failed"] == 1
    trial = json.loads((out / "metrics.json").read_text())["sources"]["ft"]["trials"][0]
    assert trial["outcome"] == "error" and "capacity" in trial["detail"].lower() or trial["detail"]


@pytest.mark.parametrize("args", [["evaluate", "--sources", "ft", "--out", ""], ["evaluate", "--out=", "--json"],
                                  ["pour", "--target-ml", "100", "--plot", ""], ["dataset", "info", ""]])
def test_an_empty_value_is_refused_not_read_as_the_current_folder(ws, fakes, args):
    code = check(ws, fakes, args)
    assert code == 2
    assert not (ws / "metrics.json").exists()
