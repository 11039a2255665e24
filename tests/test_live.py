"""The live view (``--rerun``): recordings Rerun reads back, the pour's numbers untouched, and the
option's refusals (the extra missing, a bad output place, a viewer that does not answer)."""

from __future__ import annotations

import builtins
import importlib.util
import json
import math
import socket
import subprocess
import time
import warnings

import numpy as np
import pytest
from typer.testing import CliRunner

from pourfeel.cli import app
from pourfeel.errors import PourfeelError
from pourfeel.units import newton_to_ml

HAVE_RERUN = importlib.util.find_spec("rerun") is not None
needs_rerun = pytest.mark.skipif(not HAVE_RERUN, reason="rerun-sdk not installed (the rerun extra)")
runner = CliRunner()

# a short pour (about 0.5 s of wall time)
POUR = dict(source_ml=100.0, target_ml=20.0, speed_mlps=45.0, feedback="ft", seed=0)
POUR_ARGS = ["pour", "--source-ml", "100", "--target-ml", "20", "--speed-mlps", "45"]


def run(*args: str) -> tuple[int, str]:
    res = runner.invoke(app, list(args))
    return res.exit_code, res.output


def read_rrd(path, static: bool = False) -> dict[str, list]:
    """entity path -> its temporal chunks' record batches (``static``: its static ones), read with
    Rerun's own reader; a file without its footer (not closed) warns, which fails the test."""
    import rerun as rr

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        reader = rr.chunk.RrdReader(path)
        chunks = list(reader.stream().collect().stream())
    out: dict[str, list] = {}
    for c in chunks:
        if not c.is_static:
            assert c.timeline_names == ["robot_time"], (c.entity_path, c.timeline_names)
        if c.is_static == static:
            out.setdefault(c.entity_path, []).append(c.to_record_batch())
    return out


def column(batches: list, name: str) -> np.ndarray:
    """One column of an entity's rows, in time order: times [s] or scalars (n, k)."""
    import pyarrow as pa

    t = np.concatenate([b.column("robot_time").cast(pa.int64()).to_numpy() for b in batches]) * 1e-9
    order = np.argsort(t, kind="stable")
    if name == "robot_time":
        return t[order]
    vals = [np.asarray(v, dtype=float) for b in batches for v in b.column(name).to_pylist()]
    return np.stack(vals)[order]


def rows(batches: list) -> int:
    return sum(b.num_rows for b in batches)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One short simulated pour recorded to a file, with its traces (one row per tick)."""
    pytest.importorskip("rerun")
    from pourfeel.live import LiveTarget
    from pourfeel.pour import closed_loop_pour

    path = tmp_path_factory.mktemp("live") / "pour.rrd"
    with LiveTarget(file=str(path)).open("test pour") as view:
        res = closed_loop_pour(**POUR, record=True, view=view)
    return path, res, view


@needs_rerun
def test_a_recorded_pour_reads_back_with_every_entity_and_one_row_per_tick(recorded):
    from pourfeel.live import CELL_ENTITIES, ENTITIES, FRAME_TICKS

    path, res, view = recorded
    got = read_rrd(path)
    missing = [e for e in (*ENTITIES, *CELL_ENTITIES) if "/" + e not in got]
    assert not missing, f"entities missing from the recording: {missing} (have {sorted(got)})"
    tr = res.traces
    n = len(tr["t"])
    assert n > 1000 and view.ticks == n
    for e in ("/wrist", "/joint_torques", "/controller/state", "/poured/plate", "/poured/truth", "/poured/target"):
        assert rows(got[e]) == n, e
    # the robot clock is the timeline, tick for tick
    np.testing.assert_allclose(column(got["/wrist"], "robot_time"), tr["t"], atol=1e-9)
    # NaN rows are left out: the estimate before its baseline, the reference outside PID
    assert rows(got["/poured/estimate"]) == int(np.isfinite(tr["feedback_n"]).sum())
    assert rows(got["/poured/reference"]) == int(np.isfinite(tr["reference_n"]).sum()) > 0
    # the values are the pour's own
    wrist = column(got["/wrist"], "Scalars:scalars")
    np.testing.assert_allclose(wrist[:, 0], np.degrees(tr["wrist_tilt_rad"]), atol=1e-9)
    truth = column(got["/poured/truth"], "Scalars:scalars")[:, 0]
    np.testing.assert_allclose(truth, newton_to_ml(tr["true_poured_n"]), atol=1e-9)
    tau = column(got["/joint_torques"], "Scalars:scalars")
    assert tau.shape == (n, 7) and np.isfinite(tau).all()
    assert set(column(got["/controller/state"], "Scalars:scalars")[:, 0]) >= {0.0, 1.0, 2.0, 3.0}
    # the 3D cell at 25 Hz, and a last frame once the liquid has settled
    frames = math.ceil(n / FRAME_TICKS) + 1
    for e in ("/cell/arm/capsules", "/cell/arm/cylinders", "/cell/arm/boxes", "/cell/water", "/levels"):
        assert rows(got[e]) == frames == view.frames, e
    levels = column(got["/levels"], "Scalars:scalars")
    assert levels[0, 0] == pytest.approx(POUR["source_ml"], abs=1e-6)  # source, receiver, spilled
    assert levels[-1, 1] == pytest.approx(res.poured_ml, abs=1e-6)
    assert levels[-1, 0] == pytest.approx(res.remaining_ml, abs=1e-6)
    water = column(got["/cell/water"], "Cylinders3D:lengths")
    assert water[0, 1] == 0.0 < water[-1, 1] and water[-1, 0] < water[0, 0]  # the receiver fills
    # static data shadows temporal data in Rerun: what moves or changes must not be static
    static = read_rrd(path, static=True)
    for e in ("/cell/arm/capsules", "/cell/arm/cylinders", "/cell/arm/boxes", "/cell/water"):
        names = {n for b in static[e] for n in b.schema.names}
        changing = ("translations", "centers", "quaternions") + (("lengths",) if e == "/cell/water" else ())
        moving = {n for n in names if n.split(":")[-1] in changing}
        assert not moving, (e, moving)
    assert {n for b in static["/cell/fixed/cylinders"] for n in b.schema.names} >= {"Cylinders3D:centers"}


@needs_rerun
def test_the_view_only_reads_the_pour_is_the_same_without_it(recorded):
    from pourfeel.pour import closed_loop_pour

    _, with_view, _ = recorded
    plain = closed_loop_pour(**POUR, record=True)
    a, b = with_view.to_json(), plain.to_json()
    a.pop("wall_time_s")
    b.pop("wall_time_s")
    assert a == b
    for k, v in plain.traces.items():
        np.testing.assert_array_equal(with_view.traces[k], v, err_msg=k)


@needs_rerun
def test_open_loop_pour_is_recorded_too(tmp_path):
    from pourfeel.live import LiveTarget
    from pourfeel.pour import open_loop_pour

    path = tmp_path / "open.rrd"
    with LiveTarget(file=str(path)).open("open loop") as view:
        res = open_loop_pour(source_ml=150.0, tilt_speed_dps=30.0, max_tilt_deg=40.0, view=view)
    got = read_rrd(path)
    assert rows(got["/wrist"]) == len(res.traces["t"]) == view.ticks
    assert "/poured/estimate" not in got and "/poured/target" not in got  # no controller, no target
    assert rows(got["/cell/water"]) == view.frames


@needs_rerun
def test_cli_pour_records_a_file_and_keeps_stdout_json(tmp_path):
    path = tmp_path / "sub" / "pour.rrd"
    code, out = run(*POUR_ARGS, "--rerun", str(path), "--json")
    assert code == 0, out
    assert json.loads(out)["outcome"] == "target_reached"
    got = read_rrd(path)
    assert rows(got["/wrist"]) > 1000
    assert not list(path.parent.glob(".*part*")), "the temporary recording was left behind"


@needs_rerun
def test_evaluate_records_one_file_per_pour_in_a_folder(tmp_path):
    from pourfeel.evaluation.protocols import load_protocol
    from pourfeel.evaluation.runner import evaluate, subset
    from pourfeel.live import check_target
    from pourfeel.sim.scene import GRASP_NAMES, LOCATION_NAMES

    proto = subset(load_protocol("table2", LOCATION_NAMES, GRASP_NAMES), 2)
    target = check_target(str(tmp_path / "views"), many=True)
    res = evaluate(None, proto, sources=("ft",), progress=False, live=target)
    files = sorted(p.name for p in (tmp_path / "views").iterdir())
    names = [t.name for t in proto.trials]
    assert files == [f"{i:03d}_{n}_ft.rrd" for i, n in enumerate(names)]
    for f in files:
        assert rows(read_rrd(tmp_path / "views" / f)["/wrist"]) > 1000
    plain = evaluate(None, proto, sources=("ft",), progress=False)
    assert [t.error_ml for t in res.sources["ft"].trials] == [t.error_ml for t in plain.sources["ft"].trials]


@needs_rerun
def test_bad_output_places_are_refused_before_any_pour(tmp_path):
    (tmp_path / "afile").write_text("x")
    (tmp_path / "dir.rrd").mkdir()
    for value, words in ((str(tmp_path / "pour.png"), "ending in one of .rrd"),
                         (str(tmp_path / "afile" / "pour.rrd"), "is a file, not a folder"),
                         (str(tmp_path / "dir.rrd"), "is a folder; give a file name")):
        code, out = run(*POUR_ARGS, "--rerun", value)
        assert code == 2 and words in out and out.count("\n") == 1, out
        assert "target_reached" not in out
    code, out = run("collect", "--out", str(tmp_path / "ds"), "--trials", "1", "--rerun", str(tmp_path / "c.rrd"))
    assert code == 2 and "give a folder" in out and out.count("\n") == 1, out
    assert not (tmp_path / "ds").exists()
    code, out = run("evaluate", "--sources", "ft", "--rerun", str(tmp_path / "afile"))
    assert code == 2 and "is a file; give a folder" in out, out
    code, out = run(*POUR_ARGS, "--rerun", "ftp://host/x")
    assert code == 2 and "not a Rerun viewer address" in out, out


@needs_rerun
def test_a_viewer_address_nobody_answers_is_refused(tmp_path):
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code, out = run(*POUR_ARGS, "--rerun", f"rerun+http://127.0.0.1:{port}/proxy", "--json")
    assert code == 2 and "no viewer answers" in json.loads(out[out.index("{"):])["error"]


@needs_rerun
def test_rerun_contradicts_dry_run_and_ray(tmp_path):
    code, out = run(*POUR_ARGS, "--robot", "franka:127.0.0.1", "--dry-run", "--rerun", str(tmp_path / "p.rrd"))
    assert code == 2 and "contradict" in out
    code, out = run("collect", "--out", str(tmp_path / "ds"), "--ray", "local", "--rerun", str(tmp_path / "v"))
    assert code == 2 and "--ray and --rerun contradict" in out and not (tmp_path / "ds").exists()


@needs_rerun
def test_viewer_starts_the_bundled_viewer_once_and_streams_to_its_port(monkeypatch):
    import rerun as rr

    from pourfeel.live import VIEWER_PORT, check_target

    calls = []
    monkeypatch.setattr(rr, "spawn", lambda **kw: calls.append(kw))
    target = check_target("viewer", many=True)
    assert target.url == f"rerun+http://127.0.0.1:{VIEWER_PORT}/proxy" and not calls  # checked, not started
    target.start()
    assert len(calls) == 1 and calls[0]["port"] == VIEWER_PORT and calls[0]["connect"] is False

    def broken(**kw):
        raise RuntimeError("no display")

    monkeypatch.setattr(rr, "spawn", broken)
    with pytest.raises(PourfeelError, match="cannot start the Rerun viewer.*no display"):
        target.start()


@needs_rerun
def test_a_pour_streams_to_a_running_viewer_server(tmp_path):
    """End to end over gRPC: Rerun's own server (``rerun --save``) receives the pour."""
    from pourfeel.live import _viewer_executable

    exe = _viewer_executable()
    if exe is None:
        pytest.skip("rerun-sdk's viewer binary is not installed")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    saved = tmp_path / "server.rrd"
    proc = subprocess.Popen([exe, "--port", str(port), "--save", str(saved)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30.0
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
                break
            except OSError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    pytest.skip("the Rerun server did not start here")
                time.sleep(0.2)
        code, out = run(*POUR_ARGS, "--rerun", f"rerun+http://127.0.0.1:{port}/proxy", "--json")
        assert code == 0, out
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:  # the server writes what it has received
            time.sleep(0.5)
            if saved.exists() and saved.stat().st_size > 100_000:
                break
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    import rerun as rr

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a server stopped by a signal may leave no footer
        paths = {c.entity_path for c in rr.chunk.RrdReader(saved).stream().collect().stream()}
    assert {"/wrist", "/poured/estimate", "/cell/water"} <= paths


def test_without_rerun_sdk_the_option_is_one_line_and_nothing_runs(tmp_path, monkeypatch):
    real = builtins.__import__

    def no_rerun(name, *args, **kwargs):
        if name == "rerun" or name.startswith("rerun."):
            raise ImportError(f"No module named {name!r}")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_rerun)
    hint = '--rerun needs rerun-sdk: pip install -e ".[rerun]"'
    code, out = run(*POUR_ARGS, "--rerun", str(tmp_path / "p.rrd"))
    assert code == 2 and out.strip() == f"error: {hint}", out
    code, out = run("collect", "--out", str(tmp_path / "ds"), "--trials", "1", "--rerun", str(tmp_path / "v"))
    assert code == 2 and out.strip() == f"error: {hint}", out
    assert not (tmp_path / "ds").exists() and not (tmp_path / "p.rrd").exists()
    code, out = run("evaluate", "--sources", "ft", "--rerun", "viewer", "--json")
    assert code == 2 and json.loads(out[out.index("{"):])["error"] == hint


@needs_rerun
def test_rotations_become_the_quaternions_of_the_same_rotation():
    import mujoco

    from pourfeel.live import _Scene

    rng = np.random.default_rng(0)
    quats = [rng.normal(size=4) for _ in range(500)]
    quats += [np.array(q, float) for q in ([0, 1, 1, 0], [0, 1, -1, 0], [0, 1, 2, -3], [1e-3, 1, -1, 1], [1, 0, 0, 0])]
    mats = []
    for q in quats:
        m = np.empty(9)
        mujoco.mju_quat2Mat(m, q / np.linalg.norm(q))
        mats.append(m)
    got = _Scene._quats(np.array(mats))  # x y z w
    for m, q in zip(mats, got, strict=True):
        back = np.empty(9)
        mujoco.mju_quat2Mat(back, np.array([q[3], q[0], q[1], q[2]]))
        np.testing.assert_allclose(back, m, atol=1e-9)


@needs_rerun
def test_a_hardware_pour_streams_its_time_series(tmp_path):
    from pourfeel.live import LiveTarget
    from pourfeel.sim.world import load_world
    from tests.robot.test_session import CellArm, _pour

    world = load_world(None, arm="fr3")
    arm = CellArm(world)
    path = tmp_path / "arm.rrd"
    with LiveTarget(file=str(path)).open("arm pour") as view:
        res = _pour(arm, world, view=view)
        view.end(res.to_json())
    assert res.outcome == "target_reached"
    got = read_rrd(path)
    n = view.ticks
    assert n > 300 and rows(got["/wrist"]) == rows(got["/joint_torques"]) == n
    assert rows(got["/poured/estimate"]) > 0 and rows(got["/poured/reference"]) > 0
    # on hardware: no truth, no cell in 3D (the plate only where the snapshots carry one)
    assert not [e for e in got if e.startswith(("/cell", "/levels", "/poured/truth"))]
