"""End to end over libfranka's protocol: ``pourfeel serve franka`` (the FR3 cell behind
franky-sim's server, its own process) and ``pourfeel pour --robot franka:HOST`` (franky-control,
another process). The only path from the simulated world to the controller is the network
protocol on loopback; the received volume comes from the server's truth file.

Both pours (Analytical Fz, and a Proprioceptive estimator trained here on a small FR3 campaign)
run at once on two loopback addresses. CI installs the franka extra and sets
``POURFEEL_REQUIRE_FRANKA=1``, so there a missing extra fails instead of skipping.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REQUIRED = os.environ.get("POURFEEL_REQUIRE_FRANKA") == "1"
try:
    import franky  # noqa: F401
    import franky_sim  # noqa: F401
except ImportError:  # pragma: no cover - CI installs the extra
    if REQUIRED:
        raise
    pytest.skip('the franka extra is not installed (pip install -e ".[franka]")', allow_module_level=True)

SOURCE_ML, TARGET_ML, SPEED_MLPS, SEED = 220.0, 120.0, 45.0, 0
POUR_TIMEOUT_S = 170.0


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "pourfeel.cli", *args]


class Served:
    """One ``pourfeel serve franka`` process: its address, and its truth once stopped."""

    def __init__(self, tmp: Path, name: str):
        self.truth_path = tmp / f"truth_{name}.json"
        self.log = open(tmp / f"serve_{name}.log", "w+")
        self.proc = subprocess.Popen(_cli("serve", "franka", "--truth-out", str(self.truth_path),
                                          "--seed", str(SEED), "--source-ml", str(SOURCE_ML)),
                                     stdout=subprocess.PIPE, stderr=self.log, text=True)
        self.host = None

    def wait_address(self, timeout: float = 60.0) -> str:
        t0 = time.monotonic()
        line = self.proc.stdout.readline()  # the first line says where it serves
        if not line.startswith("serving franka on ") or time.monotonic() - t0 > timeout:
            self.log.seek(0)
            raise AssertionError(f"server did not start: {line!r} {self.log.read()[-2000:]}")
        self.host = line.split()[3]
        assert self.host.startswith("127."), line  # loopback only
        return self.host

    def stop(self) -> dict:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.log.seek(0)
        assert self.truth_path.exists(), f"no truth file; server log: {self.log.read()[-2000:]}"
        return json.loads(self.truth_path.read_text())

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.log.close()


def _pour_proc(host: str, feedback: str, models: Path | None, out: Path) -> subprocess.Popen:
    args = ["pour", "--robot", f"franka:{host}", "--feedback", feedback, "--source-ml", str(SOURCE_ML),
            "--target-ml", str(TARGET_ML), "--speed-mlps", str(SPEED_MLPS), "--json"]
    if models is not None:
        args += ["--models", str(models)]
    # a Python server sharing two cores with its client can pause for a few hundred ms; a real
    # robot would not, and the robot stops turning on its own 150 ms after the last command
    env = {**os.environ, "POURFEEL_FRANKA_STALE_S": "2.0"}
    # stdout is the JSON (the contract); the driver's own notices (franky's callback-queue
    # warnings under load) go to stderr, kept beside it for the failure message
    return subprocess.Popen(_cli(*args), stdout=open(out, "w"), stderr=open(out.with_suffix(".stderr"), "w"),
                            env=env)


def _train_fr3_proprioceptive(tmp: Path) -> Path:
    from pourfeel.data.campaign import CampaignParams
    from pourfeel.data.collect import collect
    from pourfeel.estimators.pipeline import train_all
    from pourfeel.sim.world import load_world

    data, models = tmp / "fr3_campaign", tmp / "fr3_models"
    collect(data, CampaignParams(trials=8, seed=0), load_world(None, arm="fr3"), workers=1, progress=False)
    train_all(data, models, ["proprioceptive"], epochs=400, progress=False)
    return models


@pytest.fixture(scope="module")
def served_pours(tmp_path_factory):
    """Both pours over the protocol, their client results and the worlds' truths."""
    tmp = tmp_path_factory.mktemp("served")
    t0 = time.monotonic()
    servers: list[Served] = []
    clients: list[subprocess.Popen] = []
    try:
        sa = Served(tmp, "analytical")  # starts while the model trains; holds still until a client
        servers.append(sa)
        models = _train_fr3_proprioceptive(tmp)
        host_a = sa.wait_address()
        sb = Served(tmp, "proprioceptive")
        servers.append(sb)
        host_b = sb.wait_address()
        assert host_b != host_a
        clients.append(_pour_proc(host_a, "analytical-fz", None, tmp / "pour_analytical.json"))
        clients.append(_pour_proc(host_b, "proprioceptive", models, tmp / "pour_proprioceptive.json"))
        for c in clients:
            c.wait(timeout=max(5.0, POUR_TIMEOUT_S - (time.monotonic() - t0)))
        out = {}
        for name, s, c in (("analytical-fz", sa, clients[0]), ("proprioceptive", sb, clients[1])):
            path = tmp / f"pour_{name.split('-')[0]}.json"
            text = path.read_text()
            assert c.returncode == 0, text[-2000:] + path.with_suffix(".stderr").read_text()[-2000:]
            out[name] = {"client": json.loads(text), "truth": s.stop(), "models": models}
        out["wall_s"] = time.monotonic() - t0
        yield out
    finally:
        for c in clients:
            if c.poll() is None:
                c.kill()
                c.wait()
        for s in servers:
            s.kill()


@pytest.fixture(scope="module")
def in_process(served_pours):
    """The same pours run in-process, same seed (the reference for the protocol's effect)."""
    from pourfeel.pour import closed_loop_pour, load_models_dir
    from pourfeel.sim.world import load_world

    w = load_world(None, arm="fr3")
    models = load_models_dir(served_pours["proprioceptive"]["models"])
    return {fb: closed_loop_pour(w, source_ml=SOURCE_ML, target_ml=TARGET_ML, speed_mlps=SPEED_MLPS,
                                 feedback=fb, models=models, seed=SEED)
            for fb in ("analytical-fz", "proprioceptive")}


@pytest.mark.parametrize("feedback", ["analytical-fz", "proprioceptive"])
def test_served_pour_reaches_the_target_over_the_protocol(served_pours, in_process, feedback):
    r = served_pours[feedback]
    client, truth = r["client"], r["truth"]
    assert client["outcome"] == "target_reached", client
    assert client["safe_state"] == "upright"
    assert client["robot"].startswith("franka:127.")
    # the client knows its estimate, not the truth
    assert client["poured_ml"] is None and client["error_ml"] is None
    assert abs(client["estimate_ml"] - TARGET_ML) < 5.0
    # the world's truth: water conserved, the receiver got about what was asked
    total = truth["received_ml"] + truth["spilled_ml"] + truth["remaining_ml"] + truth["in_flight_ml"]
    assert total == pytest.approx(SOURCE_ML, abs=1e-6)
    assert truth["spilled_ml"] < 1.0
    assert 95.0 < truth["received_ml"] < 160.0
    # and the protocol path pours what the in-process pour of the same seed pours, within the
    # lag franky's motion generator and one served tick add
    ref = in_process[feedback]
    assert abs(truth["received_ml"] - ref.poured_ml) < 15.0, (truth["received_ml"], ref.poured_ml)
    # the client followed the robot's own clock: most ticks one control period of robot time
    assert client["robot_period_ms"]["p50"] == pytest.approx(10.0, abs=1.0)


def test_dry_run_prints_the_plan_and_moves_nothing(tmp_path):
    # no server on this address: a dry run must not need one
    code, out, err = _run("pour", "--robot", "franka:127.0.0.250", "--dry-run", "--feedback", "analytical-fz",
                          "--target-ml", "120", "--json")
    assert code == 0, err
    d = json.loads(out)
    from pourfeel.sim.world import SimCell, load_world

    cell = SimCell(load_world(None, arm="fr3"), tactile=False)
    assert d["dry_run"] is True
    assert d["waypoints"]["pour"] == pytest.approx(cell.waypoints["pour"].tolist())
    assert len(d["joint_limits_rad"]) == 7 and d["max_tilt_deg"] > 60.0
    assert 0 < d["driver"]["dynamics_factor"] <= 1.0


def test_serve_writes_the_truth_on_sigint(tmp_path):
    s = Served(tmp_path, "sigint")
    try:
        host = s.wait_address()
        assert host.startswith("127.")
        s.proc.send_signal(signal.SIGINT)
        assert s.proc.wait(timeout=60) == 0
        truth = json.loads(s.truth_path.read_text())
        # nobody poured: everything is still in the source
        assert truth["received_ml"] == 0.0 and truth["spilled_ml"] == 0.0
        assert truth["remaining_ml"] == pytest.approx(SOURCE_ML)
        assert truth["host"] == host
    finally:
        s.kill()


def _run(*args: str) -> tuple[int, str, str]:
    from typer.testing import CliRunner

    from pourfeel.cli import app

    r = CliRunner().invoke(app, list(args))
    return r.exit_code, r.stdout, r.stderr


@pytest.mark.parametrize("args, what", [(["--truth-out", "truth.txt"], "--truth-out"),
                                        (["--truth-out", "no/such/dir/t.json"], "does not exist"),
                                        (["--realtime", "-1"], "realtime"),
                                        (["--source-ml", "5000"], "source")])
def test_serve_refuses_bad_options_in_one_line(tmp_path, monkeypatch, args, what):
    monkeypatch.chdir(tmp_path)
    code, _, err = _run("serve", "franka", *args)
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and what in lines[0], err


@pytest.mark.parametrize("args, what", [
    (["--robot", "franka", "--target-ml", "120", "--feedback", "analytical-fz"], "KIND:HOST"),
    (["--robot", "ur5:10.0.0.2", "--target-ml", "120", "--feedback", "analytical-fz"], "KIND:HOST"),
    (["--robot", "franka:127.0.0.250", "--open-loop"], "--robot"),
    (["--robot", "franka:127.0.0.250", "--feedback", "ft", "--target-ml", "120"], "F/T plate"),
    (["--robot", "franka:127.0.0.250", "--feedback", "tactile", "--target-ml", "120"], "tactile"),
    (["--robot", "franka:127.0.0.250", "--feedback", "analytical-fz", "--target-ml", "400"], "target"),
    (["--dry-run", "--target-ml", "120", "--feedback", "analytical-fz"], "--robot"),
])
def test_pour_on_a_robot_refuses_bad_options_before_connecting(args, what):
    code, _, err = _run("pour", *args)
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and what in lines[0], err
