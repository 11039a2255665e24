"""Data collection on hardware: the Kortex stand-in pours, a loopback ATI sensor fed by the cell's
receiver plate weighs; same sampling, logger and dataset format as in simulation; resumable."""

from __future__ import annotations

import importlib.util
import math
import multiprocessing as mp
import re

import numpy as np
import pyarrow.parquet as pq
import pytest

from pourfeel.control.controller import ControllerParams
from pourfeel.data.campaign import CampaignParams, sample_trial
from pourfeel.data.dataset import Dataset
from pourfeel.hardware.ati import RDTClient
from pourfeel.hardware.scale import Scale, parse_scale_spec
from pourfeel.hardware.trials import collect_hardware
from pourfeel.sim.world import SimCell, WorldConfig
from pourfeel.units import ml_to_newton
from tests.hardware.rdt_server import serve_in_child
from tests.robot.kortex_standin import ScaledClock, StandinArm, install

HOST = "192.168.1.10"


@pytest.fixture
def standin(monkeypatch):
    install(monkeypatch)


def test_scale_spec():
    assert parse_scale_spec("ati:10.0.0.5").port == 49152
    assert parse_scale_spec("ati:10.0.0.5:50000").port == 50000
    with pytest.raises(Exception, match="KIND:HOST"):
        parse_scale_spec("scale:10.0.0.5")


def test_collect_on_hardware_marks_an_aborted_trial_and_resumes(standin, tmp_path):
    from pourfeel.robot.kortex import KortexRobot

    # small targets at fast speeds keep the test short; sampling, logger and format are the campaign's
    params = CampaignParams(trials=2, seed=0, target_ml=(40.0, 60.0), speed_nps=(0.6, 0.8))
    clock = ScaledClock(2.0)
    specs = [sample_trial(0, i, params) for i in range(2)]
    first = SimCell(WorldConfig(), source_ml=specs[0].source_ml, seed=specs[0].sim_seed, tactile=False)
    prompts: list[str] = []
    ctx = mp.get_context("spawn")
    wrench, ports, stop = ctx.Array("d", 6), ctx.Queue(), ctx.Event()
    child = ctx.Process(target=serve_in_child, args=(wrench, 2000.0, ports, stop), daemon=True)
    child.start()
    udp_port, tcp_port = ports.get(timeout=60)
    with StandinArm(first, host=HOST, clock=clock, start_q=first.waypoints["lift"]) as arm:
        # the receiver plate of the simulated cell is what the loopback sensor reports
        arm.on_tick.append(lambda snap: wrench.__setitem__(slice(None), list(snap.ft[-1])) if len(snap.ft) else None)

        def operator(msg: str) -> None:
            prompts.append(msg)
            i = int(re.match(r"trial (\d+):", msg).group(1))
            ml = float(re.search(r"with (\d+) ml", msg).group(1))
            assert abs(ml - specs[i].source_ml) < 0.5
            if len(prompts) > 1:  # the operator refills the cup and empties the receiver
                arm.new_trial(SimCell(WorldConfig(), source_ml=specs[i].source_ml, seed=specs[i].sim_seed,
                                      tactile=False))
                wrench[:] = [0.0] * 6
            if len(prompts) == 2:  # the second trial loses its feedback stream mid-pour
                arm._faults.clear()
                arm.inject("stop_feedback", lambda a: a.cell.tilt > math.radians(3.0))
            if len(prompts) == 3:
                arm._feedback_stopped = False
                arm._faults.clear()

        def robot():
            return KortexRobot(HOST, ("admin", "admin"), q_reference=arm.q, clock=clock, stale_after_s=1.0)

        def scale():
            return Scale(RDTClient("127.0.0.1", udp_port, calibration_port=tcp_port, rate_hz=200.0,
                                   clock=clock.now, timeout_s=2.0))  # the simulated plate filters itself

        # everything shares one interpreter here (cell, stand-in, adapter, RDT client and sensor),
        # so the feedback may stall for hundreds of ms on a loaded machine: the adapter's bound is
        # 1 s (it still ends the trial whose stream is stopped) and the controller's its maximum
        cp = ControllerParams(stale_s=2.0)
        out = tmp_path / "hw"
        live = None
        if importlib.util.find_spec("rerun") is not None:  # each trial streamed to its own recording
            from pourfeel.live import LiveTarget

            live = LiveTarget(folder=str(tmp_path / "views"))
        rep = collect_hardware(out, params, robot_factory=robot, scale=scale(), operator=operator, controller=cp,
                               live=live)
        assert rep.written == 1 and len(rep.failed) == 1, rep
        assert "aborted" in rep.failed[0].error and "robot_state_stale" in rep.failed[0].error
        rep2 = collect_hardware(out, params, robot_factory=robot, scale=scale(), operator=operator, controller=cp)
    stop.set()
    child.join(timeout=10)
    assert rep2.skipped == 1 and rep2.written == 1 and not rep2.failed, rep2
    assert len(prompts) == 3, "each attempt asked the operator once"
    if live is not None:  # the first trial's recording, and the aborted one's (what it logged, kept)
        assert (tmp_path / "views" / "trial_00000.rrd").is_file() and (tmp_path / "views" / "trial_00001.rrd").is_file()
    ds = Dataset.open(out)
    assert sorted(ds.completed_indices()) == [0, 1]
    import json

    rows = [json.loads(ln) for ln in (out / "meta" / "index.jsonl").read_text().splitlines()]
    ok = {r["index"]: r for r in rows if r["status"] == "ok"}
    for i in (0, 1):
        res = ok[i]["result"]
        assert res["outcome"] == "target_reached", res
        assert abs(res["poured_ml"] - specs[i].target_ml) < 30.0, "weighed by the scale after the pour"
        t = pq.read_table(out / "data" / f"trial_{i:05d}.parquet")
        fz = np.asarray(t.column("ft_fz"))
        assert np.nanmax(fz) > ml_to_newton(0.5 * specs[i].target_ml), "the scale saw the water land"
        assert np.all(np.isnan(np.asarray(t.column("true_poured_n")))), "no truth on hardware"


def test_evaluate_on_hardware_weighs_each_pour(standin, tmp_path):
    """... and, with rerun-sdk installed, streams the pour's time series to its own recording."""
    from pourfeel.evaluation.protocols import load_protocol
    from pourfeel.evaluation.runner import evaluate, subset
    from pourfeel.hardware.trials import hardware_eval_runner
    from pourfeel.robot.kortex import KortexRobot
    from pourfeel.sim.scene import GRASP_NAMES, LOCATION_NAMES

    proto = subset(load_protocol("table2", LOCATION_NAMES, GRASP_NAMES), 1)
    trial = proto.trials[0]
    clock = ScaledClock(2.0)
    cell = SimCell(WorldConfig(), source_ml=trial.source_ml, seed=5, tactile=False)
    ctx = mp.get_context("spawn")
    wrench, ports, stop = ctx.Array("d", 6), ctx.Queue(), ctx.Event()
    child = ctx.Process(target=serve_in_child, args=(wrench, 2000.0, ports, stop), daemon=True)
    child.start()
    udp_port, tcp_port = ports.get(timeout=60)
    prompts: list[str] = []
    live = None
    if importlib.util.find_spec("rerun") is not None:
        from pourfeel.live import LiveTarget

        live = LiveTarget(folder=str(tmp_path / "views"))
    try:
        with StandinArm(cell, host=HOST, clock=clock, start_q=cell.waypoints["lift"]) as arm:
            arm.on_tick.append(lambda snap: wrench.__setitem__(slice(None), list(snap.ft[-1]))
                               if len(snap.ft) else None)
            scale = Scale(RDTClient("127.0.0.1", udp_port, calibration_port=tcp_port, rate_hz=200.0,
                                    clock=clock.now, timeout_s=2.0))
            runner = hardware_eval_runner(
                robot_factory=lambda: KortexRobot(HOST, ("admin", "admin"), q_reference=arm.q, clock=clock,
                                                  stale_after_s=2.0),
                scale=scale, operator=prompts.append, robot_name=f"kortex:{HOST}",
                controller=ControllerParams(stale_s=2.0), live=live)  # one interpreter for everything (see above)
            with scale:
                res = evaluate(None, proto, WorldConfig(), sources=["analytical-fz"], progress=False,
                               trial_runner=runner)
            received = cell.totals_ml()["received_ml"]
    finally:
        stop.set()
        child.join(timeout=10)
    m = res.to_json()
    t = m["sources"]["analytical-fz"]["trials"][0]
    assert t["outcome"] == "target_reached", t
    assert len(prompts) == 1 and f"{trial.source_ml:.0f} ml" in prompts[0]
    # the error is the receiver weighed by the scale after the pour (the plate's own noise and drift aside)
    assert abs(t["poured_ml"] - received) < 5.0
    assert abs(t["error_ml"] - (t["poured_ml"] - trial.target_ml)) < 1e-9
    assert {"name", "error_ml", "all_poured", "duration_s"} <= set(t)
    if live is not None:
        from tests.test_live import column, read_rrd

        files = sorted((tmp_path / "views").glob("*.rrd"))
        assert [f.name for f in files] == [f"000_{trial.name}_analytical-fz.rrd"]
        rec = read_rrd(files[0])
        est = column(rec["/poured/estimate"], "Scalars:scalars")[:, 0]
        assert len(est) > 100 and np.nanmax(est) > 0.5 * trial.target_ml  # the pour's estimate, streamed
        assert "/joint_torques" in rec and "/cell" not in rec  # no 3D cell on hardware


def test_cli_hardware_options_refused_in_one_line(monkeypatch, tmp_path):
    from typer.testing import CliRunner

    from pourfeel.cli import app

    r = CliRunner().invoke(app, ["collect", "--out", str(tmp_path / "d"), "--robot", "kortex:10.0.0.2"])
    assert r.exit_code == 2 and "needs both --robot kortex:HOST and --scale ati:HOST" in r.output
    r = CliRunner().invoke(app, ["evaluate", "--robot", "kortex:10.0.0.2", "--scale", "nope:1"])
    assert r.exit_code == 2 and "--scale 'nope:1' is not KIND:HOST" in r.output
    monkeypatch.setitem(__import__("sys").modules, "kortex_api", None)
    r = CliRunner().invoke(app, ["collect", "--out", str(tmp_path / "d"), "--robot", "kortex:10.0.0.2",
                                 "--scale", "ati:10.0.0.3"])
    assert r.exit_code == 2 and "kortex_api is not installed" in r.output
