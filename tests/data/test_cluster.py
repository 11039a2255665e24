"""Campaign trials on Ray (pourfeel.data.cluster): the pool's files bit for bit, failures, resume.

One local Ray instance with 2 CPUs serves the module (it takes a few seconds to start); the tests
that need Ray skip when it is not installed (``pip install -e ".[ray]"``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from pourfeel.data import cluster
from pourfeel.data.campaign import CampaignInterrupted, CampaignParams, run_campaign
from pourfeel.data.cluster import RayTarget, check_address
from pourfeel.data.dataset import Dataset
from pourfeel.errors import ConfigError

from . import fake_trials
from .fake_trials import (
    crashing_run_trial,
    failing_run_trial,
    fake_run_trial,
    hanging_run_trial,
    slow_run_trial,
)

REPO = Path(__file__).resolve().parents[2]

RUN_SPECIFIC_INFO = {"created_utc"}
"""info.json fields that legitimately differ between two runs of the same campaign."""
RUN_SPECIFIC_RECORD = {"wall_s"}
"""Index-record fields that legitimately differ (the order of the records is the order trials
finished in, which differs too: records are compared by trial index)."""


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray instance with 2 CPUs for the whole module (run_campaign uses a running session)."""
    ray = pytest.importorskip("ray")
    # pytest imports the helpers as a top-level "data" package the workers cannot import: send them by value
    ray.cloudpickle.register_pickle_by_value(fake_trials)
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield RayTarget("local")
    ray.shutdown()
    ray.cloudpickle.unregister_pickle_by_value(fake_trials)


def trial_files(root: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((root / "data").glob("trial_*.parquet"))}


def index_records(root: Path) -> dict[int, dict]:
    """The latest index record of each trial, without the run-specific fields."""
    out = {}
    for line in (root / "meta" / "index.jsonl").read_text().splitlines():
        rec = json.loads(line)
        out[rec["index"]] = {k: v for k, v in rec.items() if k not in RUN_SPECIFIC_RECORD}
    return dict(sorted(out.items()))


def info_doc(root: Path) -> dict:
    doc = json.loads((root / "meta" / "info.json").read_text())
    return {k: v for k, v in doc.items() if k not in RUN_SPECIFIC_INFO}


def assert_same_dataset(a: Path, b: Path, n: int) -> None:
    fa, fb = trial_files(a), trial_files(b)
    assert list(fa) == [f"trial_{i:05d}.parquet" for i in range(n)]
    assert fa == fb  # byte for byte
    ra, rb = index_records(a), index_records(b)
    assert list(ra) == list(range(n)) and ra == rb  # sha256, size, params, results, rows
    assert info_doc(a) == info_doc(b)


# --- without a Ray session (these run before the module's instance starts) -------------------


def test_addresses_are_checked():
    for ok in ("auto", "local", "10.0.0.5:6379", "head-node.lan:6379", "ray://10.0.0.5:10001", "[::1]:6379"):
        assert check_address(ok) == ok
    for bad in ("", "Auto", "10.0.0.5", "10.0.0.5:0", "10.0.0.5:70000", "http://h:1", "h:port", 6379, None):
        with pytest.raises(ConfigError, match="not a Ray address; valid: auto"):
            check_address(bad)
    with pytest.raises(ConfigError, match="local Ray instance only"):
        RayTarget("auto", num_cpus=2)
    with pytest.raises(ConfigError, match="max_inflight 0"):
        RayTarget("auto", max_inflight=0)
    with pytest.raises(ConfigError, match="workers is the process pool's"):
        run_campaign("unused", CampaignParams(trials=1), fake_run_trial, workers=2, ray=RayTarget("local"))


def test_without_ray_the_campaign_and_the_cli_stop_before_any_work(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from pourfeel.cli import app

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ConfigError, match=r'pip install -e "\.\[ray\]"'):
        run_campaign(tmp_path / "ds", CampaignParams(trials=2), fake_run_trial, progress=False,
                     ray=RayTarget("local"))
    assert not (tmp_path / "ds").exists()
    res = CliRunner().invoke(app, ["collect", "--out", str(tmp_path / "cli"), "--trials", "2", "--ray", "auto"])
    assert res.exit_code == 2
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and 'pip install -e ".[ray]"' in lines[0], res.output
    assert not (tmp_path / "cli").exists()


def test_code_id_changes_with_the_code(tmp_path, monkeypatch):
    import pourfeel

    here = cluster.code_id()
    assert here.startswith(pourfeel.__version__ + "+") and cluster.code_id() == here
    cluster.code_id.cache_clear()
    try:
        fake = tmp_path / "pourfeel"
        fake.mkdir()
        (fake / "__init__.py").write_text(Path(pourfeel.__file__).read_text() + "\n# changed\n")
        monkeypatch.setattr(pourfeel, "__file__", str(fake / "__init__.py"))
        assert cluster.code_id() != here
    finally:
        cluster.code_id.cache_clear()


def test_cli_refuses_an_address_nobody_answers_at_before_any_work(tmp_path):
    """Before the module's Ray session starts: with one running, the campaign would use it."""
    ray = pytest.importorskip("ray")
    assert not ray.is_initialized()
    from typer.testing import CliRunner

    from pourfeel.cli import app

    res = CliRunner().invoke(app, ["collect", "--out", str(tmp_path / "ds"), "--trials", "2",
                                   "--ray", "127.0.0.1:1", "--json"])
    assert res.exit_code == 2
    doc = json.loads(res.stdout)
    assert doc["exit_code"] == 2 and "no Ray cluster answers at 127.0.0.1:1" in doc["error"]
    assert not (tmp_path / "ds").exists()
    res = CliRunner().invoke(app, ["collect", "--out", str(tmp_path / "ds"), "--ray", "auto", "--workers", "0"])
    assert res.exit_code == 2 and "--workers 0 is out of range" in res.output


# --- on a local Ray instance -----------------------------------------------------------------


def test_ray_writes_the_pools_files_bit_for_bit(tmp_path, local_ray):
    p = CampaignParams(trials=6, seed=4)
    world = {"noise": {"tau_std": 0.05}}
    pool = run_campaign(tmp_path / "pool", p, fake_run_trial, workers=2, progress=False, world_config_json=world)
    on_ray = run_campaign(tmp_path / "ray", p, fake_run_trial, progress=False, world_config_json=world, ray=local_ray)
    assert pool.written == on_ray.written == 6 and not pool.failed and not on_ray.failed
    assert on_ray.rows_written == pool.rows_written > 0
    assert_same_dataset(tmp_path / "pool", tmp_path / "ray", 6)
    assert all(r.wall_s is not None and r.wall_s > 0 for r in Dataset.open(tmp_path / "ray").trials())


def test_failing_trials_read_as_in_the_pool(tmp_path, local_ray):
    p = CampaignParams(trials=6, seed=2)
    pool = run_campaign(tmp_path / "pool", p, failing_run_trial, workers=2, progress=False)
    on_ray = run_campaign(tmp_path / "ray", p, failing_run_trial, progress=False, ray=local_ray)
    errors = {r.index: r.error for r in on_ray.failed}
    assert errors == {r.index: r.error for r in pool.failed} and sorted(errors) == [1, 4]
    assert "simulated failure in trial 1" in errors[1]
    assert trial_files(tmp_path / "pool") == trial_files(tmp_path / "ray")
    assert index_records(tmp_path / "pool") == index_records(tmp_path / "ray")


def test_a_crashed_task_is_a_failed_trial_and_a_resume_runs_only_it(tmp_path, local_ray):
    p = CampaignParams(trials=6, seed=5)
    rep = run_campaign(tmp_path / "ds", p, crashing_run_trial, progress=False, ray=local_ray)
    assert [r.index for r in rep.failed] == [2] and rep.written == 5  # a crash loses no other trial
    assert "WorkerCrashedError" in rep.failed[0].error and "resume to retry" in rep.failed[0].error
    again = run_campaign(tmp_path / "ds", p, fake_run_trial, progress=False, ray=local_ray)
    assert again.skipped == 5 and again.written == 1 and not again.failed
    run_campaign(tmp_path / "ref", p, fake_run_trial, workers=1, progress=False)
    assert trial_files(tmp_path / "ds") == trial_files(tmp_path / "ref")
    assert index_records(tmp_path / "ds") == index_records(tmp_path / "ref")


def test_a_node_with_other_code_writes_nothing(tmp_path, local_ray, monkeypatch):
    monkeypatch.setattr(cluster, "code_id", lambda: "0.0.0+0000000000000000")  # the driver's side only
    rep = run_campaign(tmp_path / "ds", CampaignParams(trials=3, seed=1), fake_run_trial, progress=False,
                       ray=local_ray)
    assert rep.written == 0 and sorted(r.index for r in rep.failed) == [0, 1, 2]
    assert all("install the same pourfeel on every node" in r.error for r in rep.failed)
    assert trial_files(tmp_path / "ds") == {}


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_a_stop_keeps_finished_trials_and_a_resume_completes_them(tmp_path, local_ray, sig):
    p = CampaignParams(trials=10, seed=3)
    root = tmp_path / "ds"

    def interrupt_after_the_first_file() -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not list((root / "data").glob("trial_*.parquet")):
            time.sleep(0.02)
        os.kill(os.getpid(), sig)

    threading.Thread(target=interrupt_after_the_first_file, daemon=True).start()
    with pytest.raises(CampaignInterrupted, match="run the same command again") as exc:
        run_campaign(root, p, slow_run_trial, progress=False, ray=local_ray)
    assert exc.value.report.interrupted
    # every file written before the stop counts on resume (one the stop caught before its index
    # record is indexed from its own metadata), and only the rest run
    kept = len(trial_files(root))
    assert 1 <= kept < 10 and exc.value.report.complete <= kept
    rep = run_campaign(root, p, fake_run_trial, progress=False, ray=local_ray)
    assert rep.skipped == kept and rep.written == 10 - kept and not rep.failed
    run_campaign(tmp_path / "ref", p, fake_run_trial, workers=2, progress=False)
    assert_same_dataset(root, tmp_path / "ref", 10)


def test_a_stop_cancels_the_trials_still_running_after_the_grace(tmp_path, local_ray, monkeypatch):
    # no grace: the interrupt cancels the minute-long trials in flight, and a resume runs them all
    monkeypatch.setattr(cluster, "CANCEL_GRACE_S", 0.0)
    p = CampaignParams(trials=4, seed=6)
    root = tmp_path / "ds"

    def interrupt_soon() -> None:
        time.sleep(2.0)  # the tasks are running by then
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=interrupt_soon, daemon=True).start()
    with pytest.raises(CampaignInterrupted, match="run the same command again") as exc:
        run_campaign(root, p, hanging_run_trial, progress=False, ray=local_ray)
    assert exc.value.report.interrupted and trial_files(root) == {}
    rep = run_campaign(root, p, fake_run_trial, progress=False, ray=local_ray)
    assert rep.written == 4 and not rep.failed


def test_cli_collect_on_ray_matches_the_pool(tmp_path):
    """The simulated campaign itself, through `pourfeel collect --ray local` (its own Ray instance)."""
    pytest.importorskip("ray")
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    outs = {}
    for name, extra in (("pool", ["--workers", "2"]), ("ray", ["--ray", "local", "--workers", "2"])):
        cmd = [sys.executable, "-m", "pourfeel.cli", "collect", "--trials", "3", "--seed", "7",
               "--out", str(tmp_path / name), "--json", *extra]
        res = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr[-2000:]
        outs[name] = json.loads(res.stdout)  # Ray writes nothing on stdout: the JSON stays whole
    assert outs["ray"]["written"] == outs["pool"]["written"] == 3
    assert_same_dataset(tmp_path / "pool", tmp_path / "ray", 3)


class _Stop(Exception):
    """Raised by :func:`_stop_at_collect`'s stand-in once it has seen collect's arguments."""


def _stop_at_collect(monkeypatch, module) -> dict:
    """Replace ``module.collect`` with a stand-in that records its keyword arguments and stops."""
    seen: dict = {}

    def fake_collect(out, params, world, **kw):
        seen.update(kw)
        raise _Stop

    monkeypatch.setattr(module, "collect", fake_collect)
    return seen


def test_reproduce_hands_its_campaign_to_ray(monkeypatch, tmp_path):
    """`reproduce --ray` collects on Ray (the same collect, with the target) and nothing else changes."""
    import pourfeel.evaluation.reproduce as rp
    from pourfeel.data.cluster import RayTarget

    seen = _stop_at_collect(monkeypatch, rp)
    Stop = _Stop
    target = RayTarget("local", num_cpus=2)
    with pytest.raises(Stop):
        rp.reproduce(tmp_path / "run", quick=True, workers=1, progress=False, ray=target)
    assert seen["ray"] is target and "workers" not in seen
    seen.clear()
    with pytest.raises(Stop):
        rp.reproduce(tmp_path / "run", quick=True, workers=1, progress=False)
    assert "ray" not in seen and seen["workers"] == 1


def test_study_hands_each_robots_campaign_to_ray(monkeypatch, tmp_path):
    import pourfeel.data.collect as pc
    from pourfeel.data.cluster import RayTarget
    from pourfeel.evaluation.reproduce import ReproduceSizes
    from pourfeel.study import study_robots

    seen = _stop_at_collect(monkeypatch, pc)
    Stop = _Stop
    target = RayTarget("local", num_cpus=2)
    with pytest.raises(Stop):
        study_robots(tmp_path / "s", 1, workers=1, progress=False, ray=target,
                     sizes=ReproduceSizes(trials=4, epochs=1, table2_trials=1, novel_trials=1))
    assert seen["ray"] is target and "workers" not in seen
