"""Trial sampling and the campaign runner: determinism, failures, resume, workers."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pourfeel.data.campaign import (
    CampaignInterrupted,
    CampaignParams,
    TrialSpec,
    run_campaign,
    sample_trial,
)
from pourfeel.data.dataset import Dataset
from pourfeel.errors import ConfigError, DatasetError

from . import fake_trials
from .fake_trials import (
    crashing_run_trial,
    failing_run_trial,
    fake_run_trial,
    not_a_table_run_trial,
)

WORLD = {"liquid": {"discharge_coefficient": 0.6}, "noise": {"tau_std": 0.05}}


def files(root: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((root / "data").glob("trial_*.parquet"))}


# --- sampling ------------------------------------------------------------------------------------


def test_sampling_ranges_and_the_75_percent_cap():
    p = CampaignParams()
    specs = [sample_trial(3, i) for i in range(4000)]
    a = {f: np.array([getattr(s, f) for s in specs]) for f in ("p_gain", "d_gain", "speed_nps", "source_ml", "target_ml", "target_ml_drawn")}
    for f, (lo, hi) in [("p_gain", p.p_gain), ("d_gain", p.d_gain), ("speed_nps", p.speed_nps),
                        ("source_ml", p.source_ml), ("target_ml_drawn", p.target_ml)]:
        assert a[f].min() >= lo and a[f].max() <= hi
        # uniform: spans the range, mean near the middle (4000 draws: sd of the mean ~0.5 % of the width)
        assert a[f].min() < lo + 0.01 * (hi - lo) and a[f].max() > hi - 0.01 * (hi - lo)
        assert abs(a[f].mean() - (lo + hi) / 2) < 0.03 * (hi - lo)
    cap = 0.75 * a["source_ml"]
    np.testing.assert_allclose(a["target_ml"], np.minimum(a["target_ml_drawn"], cap))
    capped = a["target_ml_drawn"] > cap
    # P(T > 0.75 S) = E[(306 - 0.75 S) / 205] = (306 - 0.75 * 275) / 205 = 0.487: the cap binds often
    assert capped.mean() == pytest.approx(0.4866, abs=0.03)
    assert (a["target_ml"] <= cap + 1e-12).all()
    assert all(s.capped == c for s, c in zip(specs, capped, strict=True))


def test_sampling_is_deterministic_per_seed_and_index():
    a, b = sample_trial(11, 5), sample_trial(11, 5)
    assert a == b
    assert sample_trial(11, 6) != a and sample_trial(12, 5) != a
    seeds = {sample_trial(11, i).sim_seed for i in range(500)}
    assert len(seeds) == 500 and all(0 <= s < 2**63 for s in seeds)
    d = a.to_params()
    assert d["index"] == 5 and d["target_n"] == pytest.approx(a.target_ml * 9.81e-3)
    assert d["speed_mlps"] == pytest.approx(a.speed_nps / 9.81e-3)
    # narrower ranges change the draws' scale, not the stream: same seed, same uniforms
    narrow = CampaignParams(p_gain=(0.5, 0.5))
    assert sample_trial(11, 5, narrow).p_gain == 0.5
    assert sample_trial(11, 5, narrow).d_gain == a.d_gain


def test_campaign_params_validation():
    with pytest.raises(ConfigError, match="lower bound"):
        CampaignParams(speed_nps=(0.8, 0.1))
    with pytest.raises(ConfigError, match="out of range"):
        CampaignParams(trials=0)
    with pytest.raises(ConfigError, match="index"):
        sample_trial(0, -1)
    assert "trials" not in CampaignParams().dataset_config()


# --- running -------------------------------------------------------------------------------------


def test_one_worker_vs_two_workers_identical(tmp_path):
    p = CampaignParams(trials=6, seed=4)
    r1 = run_campaign(tmp_path / "w1", p, fake_run_trial, workers=1, progress=False, world_config_json=WORLD)
    r2 = run_campaign(tmp_path / "w2", p, fake_run_trial, workers=2, progress=False, world_config_json=WORLD)
    assert r1.written == r2.written == 6 and not r1.failed and not r2.failed
    f1, f2 = files(tmp_path / "w1"), files(tmp_path / "w2")
    assert list(f1) == [f"trial_{i:05d}.parquet" for i in range(6)]
    assert f1 == f2  # byte for byte
    d1, d2 = Dataset.open(tmp_path / "w1"), Dataset.open(tmp_path / "w2")
    assert [r.params for r in d1.trials()] == [r.params for r in d2.trials()]
    assert d1.trials()[3].params == sample_trial(4, 3).to_params()
    assert d1.trials()[3].result["poured_ml"] > 0
    assert d1.info.config == json.loads(json.dumps({"world": WORLD, "campaign": p.dataset_config()}))


def test_resume_skips_completed_and_extends(tmp_path):
    p = CampaignParams(trials=3, seed=1)
    run_campaign(tmp_path / "ds", p, fake_run_trial, workers=1, progress=False)
    again = run_campaign(tmp_path / "ds", p, fake_run_trial, workers=1, progress=False)
    assert again.skipped == 3 and again.written == 0
    more = run_campaign(tmp_path / "ds", dataclasses.replace(p, trials=5), fake_run_trial, workers=1, progress=False)
    assert more.skipped == 3 and more.written == 2
    run_campaign(tmp_path / "ref", dataclasses.replace(p, trials=5), fake_run_trial, workers=1, progress=False)
    assert files(tmp_path / "ds") == files(tmp_path / "ref")
    assert Dataset.open(tmp_path / "ds").info.planned_trials == 5


def test_resume_with_another_config_is_refused(tmp_path):
    p = CampaignParams(trials=2, seed=1)
    run_campaign(tmp_path / "ds", p, fake_run_trial, workers=1, progress=False, world_config_json=WORLD)
    with pytest.raises(DatasetError, match="different config.*seed: 1 \\(dataset\\) vs 2"):
        run_campaign(tmp_path / "ds", dataclasses.replace(p, seed=2), fake_run_trial, workers=1, progress=False,
                     world_config_json=WORLD)
    with pytest.raises(DatasetError, match="config.world.noise.tau_std"):
        run_campaign(tmp_path / "ds", p, fake_run_trial, workers=1, progress=False,
                     world_config_json='{"liquid": {"discharge_coefficient": 0.6}, "noise": {"tau_std": 0.1}}')


@pytest.mark.parametrize("workers", [1, 2])
def test_failing_trials_are_recorded_and_the_rest_kept(tmp_path, workers):
    p = CampaignParams(trials=6, seed=2)
    rep = run_campaign(tmp_path / "ds", p, failing_run_trial, workers=workers, progress=False)
    assert rep.written == 4 and [r.index for r in rep.failed] == [1, 4]
    assert "ValueError: simulated failure in trial 1" in rep.failed[0].error
    assert rep.failed[0].params == sample_trial(2, 1).to_params()
    ds = Dataset.open(tmp_path / "ds")
    assert ds.completed_indices() == [0, 2, 3, 5] and [r.index for r in ds.failed()] == [1, 4]
    assert ds.summary()["failed_indices"] == [1, 4]
    # resume retries the failures (here the trial function has been fixed)
    rep = run_campaign(tmp_path / "ds", p, fake_run_trial, workers=1, progress=False)
    assert rep.written == 2 and rep.skipped == 4 and not rep.failed
    assert Dataset.open(tmp_path / "ds").completed_indices() == list(range(6))


def test_bad_return_value_is_a_failed_trial(tmp_path):
    rep = run_campaign(tmp_path / "ds", CampaignParams(trials=1), not_a_table_run_trial, workers=1, progress=False)
    assert "must return (pyarrow.Table, dict)" in rep.failed[0].error


def test_a_dying_worker_loses_no_other_trial(tmp_path):
    p = CampaignParams(trials=8, seed=5)
    rep = run_campaign(tmp_path / "ds", p, crashing_run_trial, workers=2, progress=False)
    failed = [r.index for r in rep.failed]
    assert 2 in failed and all("worker process died" in r.error for r in rep.failed)
    assert rep.written + len(failed) == 8
    rep = run_campaign(tmp_path / "ds", p, fake_run_trial, workers=2, progress=False)
    # a trial beside the crash may have finished its file before the pool broke (its result, not
    # its file, was lost): the resume finds it complete and skips it; nothing is run twice
    assert 1 <= rep.written <= len(failed) and rep.written + rep.skipped == 8 and not rep.failed
    run_campaign(tmp_path / "ref", p, fake_run_trial, workers=1, progress=False)
    assert files(tmp_path / "ds") == files(tmp_path / "ref")


_KILLED_RUN = """
import sys
from pourfeel.data.campaign import CampaignParams, run_campaign
from tests.data.fake_trials import slow_run_trial
run_campaign(sys.argv[1], CampaignParams(trials=8, seed=9), slow_run_trial, workers=1, progress=False)
"""


def test_resume_after_a_killed_campaign_matches_an_uninterrupted_run(tmp_path):
    root = tmp_path / "ds"
    repo = Path(fake_trials.__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_RUN, str(root)], cwd=repo,
                            env={**os.environ, "PYTHONPATH": str(repo)})
    try:
        deadline = time.monotonic() + 60
        while len(list((root / "data").glob("trial_*.parquet"))) < 3:
            assert proc.poll() is None, "the campaign process ended early"
            assert time.monotonic() < deadline, "the campaign process wrote nothing"
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)  # no cleanup of any kind
    finally:
        proc.wait()
    done = len(list((root / "data").glob("trial_*.parquet")))
    assert 3 <= done < 8
    # what a kill in the middle of a write leaves behind, and a torn index line
    (root / "data" / ".trial_00007.parquet.4242.0badf00d.tmp").write_bytes(b"PAR1 partial")
    with open(root / "meta/index.jsonl", "a") as fh:
        fh.write('{"index": 5, "sta')
    rep = run_campaign(root, CampaignParams(trials=8, seed=9), fake_run_trial, workers=2, progress=False)
    assert rep.skipped == done and rep.written == 8 - done
    ref = tmp_path / "ref"
    run_campaign(ref, CampaignParams(trials=8, seed=9), fake_run_trial, workers=1, progress=False)
    assert files(root) == files(ref)  # every trial present once, identical
    assert sorted(p.name for p in (root / "data").iterdir()) == [f"trial_{i:05d}.parquet" for i in range(8)]
    ds = Dataset.open(root)
    assert ds.completed_indices() == list(range(8)) and not ds._index_dirty


def interrupting_run_trial(spec: TrialSpec):
    if spec.index == 2:
        raise KeyboardInterrupt
    return fake_run_trial(spec)


def test_ctrl_c_keeps_what_completed(tmp_path):
    p = CampaignParams(trials=5, seed=3)
    with pytest.raises(CampaignInterrupted, match="2 of 5 trials complete.*run the same command again") as exc:
        run_campaign(tmp_path / "ds", p, interrupting_run_trial, workers=1, progress=False)
    assert exc.value.report.interrupted and exc.value.report.written == 2
    rep = run_campaign(tmp_path / "ds", p, fake_run_trial, workers=1, progress=False)
    assert rep.skipped == 2 and rep.written == 3


def test_progress_bar_runs(tmp_path, capsys):
    rep = run_campaign(tmp_path / "ds", CampaignParams(trials=2), fake_run_trial, workers=1, progress=True)
    assert rep.written == 2 and rep.trials_per_s > 0
    assert set(rep.to_dict()) >= {"planned", "written", "failed", "trials_per_s"}


def test_argument_checks(tmp_path):
    with pytest.raises(ConfigError, match="workers"):
        run_campaign(tmp_path / "ds", CampaignParams(trials=1), fake_run_trial, workers=0, progress=False)
    with pytest.raises(ConfigError, match="mp_context"):
        run_campaign(tmp_path / "ds", CampaignParams(trials=1), fake_run_trial, progress=False, mp_context="threads")
    with pytest.raises(ConfigError, match="not valid JSON"):
        run_campaign(tmp_path / "ds", CampaignParams(trials=1), fake_run_trial, progress=False, world_config_json="{")


# --- bad trial files on resume ----------------------------------------------------------------------


def test_resume_quarantines_bad_trial_files_and_redoes_them(tmp_path):
    from pourfeel.data.dataset import write_trial_file

    p = CampaignParams(trials=6, seed=3)
    root = tmp_path / "ds"
    run_campaign(root, p, fake_run_trial, workers=1, progress=False)
    good = files(root)
    data = root / "data"
    (data / "trial_00001.parquet").write_bytes(good["trial_00001.parquet"][:5000])  # truncated
    (data / "trial_00002.parquet").write_bytes(np.random.default_rng(0).bytes(4000))  # random
    other = tmp_path / "other"  # another campaign (seed): a whole pourfeel trial of another dataset
    run_campaign(other, CampaignParams(trials=4, seed=8), fake_run_trial, workers=1, progress=False)
    os.replace(other / "data/trial_00003.parquet", data / "trial_00003.parquet")
    # a whole trial file of this dataset, but holding another trial's parameters, with no index record
    ds = Dataset.open(root)
    write_trial_file(root, ds.info, 4, sample_trial(3, 5).to_params(), fake_trials.fake_table(5, seed=3))
    index = root / "meta/index.jsonl"
    index.write_text("".join(x + "\n" for x in index.read_text().splitlines() if json.loads(x)["index"] != 4))
    bad_bytes = {n: (data / n).read_bytes() for n in ("trial_00001.parquet", "trial_00002.parquet",
                                                      "trial_00003.parquet", "trial_00004.parquet")}

    s = Dataset.open(root).summary()
    assert s["trials"] == 2 and [b["index"] for b in s["bad_trials"]] == [1, 2, 3, 4]  # dataset info lists them
    rep = run_campaign(root, p, fake_run_trial, workers=2, progress=False)
    assert rep.skipped == 2 and rep.written == 4
    assert sorted(q["index"] for q in rep.quarantined) == [1, 2, 3, 4]
    reasons = {q["index"]: q["reason"] for q in rep.quarantined}
    assert "not a readable Parquet file" in reasons[1] and "not a readable Parquet file" in reasons[2]
    assert "written for another dataset" in reasons[3]
    assert "not this campaign's trial 4" in reasons[4]
    assert files(root) == good  # every trial present once, as an uninterrupted run wrote it
    kept = {q["file"].split("/")[-1]: (root / q["moved_to"]).read_bytes() for q in rep.quarantined}
    assert kept == bad_bytes  # the bad files are kept aside, byte for byte
    assert len(list((root / "quarantine").glob("*.reason.txt"))) == 4
    again = Dataset.open(root)
    assert again.completed_indices() == list(range(6)) and again.bad_trials() == [] and not again._index_dirty
    assert again.summary()["quarantined"] == 4


# --- the campaign process killed: no worker outlives it, a resume loses and duplicates nothing --------


def _proc_stat(pid: int) -> tuple[int, str, int] | None:
    """(ppid, state, start time) of a live process, None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    f = text[text.rindex(")") + 2:].split()
    return int(f[1]), f[0], int(f[19])


def _children(pid: int) -> dict[int, tuple[int, str]]:
    """pid -> (start time, command line) of the live children of ``pid``."""
    out = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            st = _proc_stat(int(d))
            if st is not None and st[0] == pid and st[1] != "Z":
                with contextlib.suppress(OSError):
                    out[int(d)] = (st[2], Path(f"/proc/{d}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"))
    return out


def _alive(procs: dict[int, tuple[int, str]]) -> list[int]:
    alive = []
    for pid, (start, _cmd) in procs.items():
        st = _proc_stat(pid)
        if st is not None and st[2] == start and st[1] != "Z":  # same process (not a reused pid), not a zombie
            alive.append(pid)
    return alive


def _interrupt_collect(cmd: list[str], repo: Path, env: dict[str, str], root: Path, sig: str) -> None:
    """Start ``cmd``, send ``sig`` once a new trial file appears (to the process group for SIGINT,
    as Ctrl-C in a terminal does), and check that none of its processes outlives it."""
    before = len(list((root / "data").glob("trial_*.parquet"))) if (root / "data").is_dir() else 0
    proc = subprocess.Popen(cmd, cwd=repo, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    seen: dict[int, tuple[int, str]] = {}
    try:
        deadline = time.monotonic() + 120
        while not (root / "data").is_dir() or len(list((root / "data").glob("trial_*.parquet"))) <= before:
            seen.update(_children(proc.pid))
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the campaign wrote nothing"
            time.sleep(0.02)
        seen.update(_children(proc.pid))
        if sig == "SIGINT":
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(getattr(signal, sig))
        _out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode != 0, "the campaign finished before the signal: nothing was interrupted"
    workers = [p for p, (_, c) in seen.items() if "multiprocessing.spawn" in c]
    assert len(workers) == 2, f"expected the 2 workers among the children {seen}"
    deadline = time.monotonic() + 30  # a hang guard, not a speed claim
    while _alive(seen) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _alive(seen) == [], f"processes of the campaign stopped by {sig} still running: {_alive(seen)}"
    if sig != "SIGKILL":
        assert b"Traceback" not in err and b"interrupted" in err, err[-2000:]


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc (Linux)")
def test_interrupted_collect_leaves_no_process_and_resumes_exactly(tmp_path):
    """Ctrl-C, SIGTERM and SIGKILL of a real `pourfeel collect` with 2 workers, one after the
    other on the same folder: no worker or resource tracker outlives it, and the final resume
    holds every trial exactly once, readable, with the campaign's parameters."""
    # each stop lands after one new trial file (2 workers: sometimes two, as trials that start
    # together can end together), so after three stops at least 4 trials are left for the last
    # one to interrupt
    n = 10
    root = tmp_path / "ds"
    repo = Path(fake_trials.__file__).resolve().parents[2]
    cmd = [sys.executable, "-m", "pourfeel.cli", "collect", "--trials", str(n), "--workers", "2", "--out", str(root),
           "--json"]
    env = {**os.environ, "PYTHONPATH": str(repo)}
    for sig in ("SIGINT", "SIGTERM", "SIGKILL"):
        _interrupt_collect(cmd, repo, env, root, sig)
    assert len(list((root / "data").glob("trial_*.parquet"))) < n
    res = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads(res.stdout)["complete"] == n
    assert sorted(p.name for p in (root / "data").iterdir()) == [f"trial_{i:05d}.parquet" for i in range(n)]
    ds = Dataset.open(root)
    assert ds.completed_indices() == list(range(n)) and ds.bad_trials() == [] and ds.failed() == []
    for i in range(n):
        assert ds.read_trial(i, ["t"]).num_rows == ds.trials()[i].rows > 0
        assert ds.trials()[i].params == json.loads(json.dumps(sample_trial(0, i).to_params()))
    ok = [json.loads(x)["index"] for x in (root / "meta/index.jsonl").read_text().splitlines()
          if json.loads(x)["status"] == "ok"]
    assert sorted(ok) == sorted(set(ok)) == list(range(n))  # one record per trial, none twice


@pytest.mark.parametrize("ctx", ["forkserver", "fork"])
def test_other_start_methods_run_the_same_trials(tmp_path, ctx):
    """The workers' die-with-the-parent set-up also holds where their parent is a fork server."""
    import multiprocessing

    if ctx not in multiprocessing.get_all_start_methods():
        pytest.skip(f"{ctx} is not available here")
    p = CampaignParams(trials=4, seed=1)
    rep = run_campaign(tmp_path / "ds", p, fake_run_trial, workers=2, progress=False, mp_context=ctx)
    assert rep.written == 4 and not rep.failed
    run_campaign(tmp_path / "ref", p, fake_run_trial, workers=1, progress=False)
    assert files(tmp_path / "ds") == files(tmp_path / "ref")
