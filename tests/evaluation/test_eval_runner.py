"""Closed-loop evaluation: metrics, shared per-trial seeds, skipped sources, worker-count invariance."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pourfeel.errors import ConfigError
from pourfeel.evaluation.protocols import Protocol, ProtocolTrial, load_protocol
from pourfeel.evaluation.runner import (
    EvaluationResult,
    SourceResult,
    TrialOutcome,
    evaluate,
    subset,
    trial_grasp,
    trial_seed,
)
from pourfeel.sim.world import WorldConfig

PROTOCOL_TOML = """
[[trial]]
name = "small"
speed_mlps = 45
source_ml = 150
target_ml = 60

[[trial]]
name = "offset-grasp"
speed_mlps = 80
source_ml = 160
target_ml = 70
grasp_height_mm = 5
"""


@pytest.fixture(scope="module")
def protocol(tmp_path_factory) -> Protocol:
    p = tmp_path_factory.mktemp("proto") / "tiny.toml"
    p.write_text(PROTOCOL_TOML)
    return load_protocol(p)


@pytest.fixture(scope="module")
def result(protocol) -> EvaluationResult:
    return evaluate(None, protocol, sources=("ft", "analytical-fz", "tactile"), seed=3, progress=False)


def test_metrics_layout_and_summary(result, protocol):
    js = json.loads(json.dumps(result.to_json(), allow_nan=False))
    assert js["protocol"] == "tiny"
    assert set(js["sources"]) == {"ft", "analytical-fz"}
    assert "tactile" in js["skipped"] and "trained tactile estimator" in js["skipped"]["tactile"]
    for src in ("ft", "analytical-fz"):
        d = js["sources"][src]
        assert {"trials", "avg_ml", "rmse_ml", "std_ml"} <= set(d)
        assert [t["name"] for t in d["trials"]] == ["small", "offset-grasp"]
        for t in d["trials"]:
            assert {"name", "error_ml", "all_poured", "outcome", "spilled_ml"} <= set(t)
            # accuracy is the receiver weighed after the pour, minus the target
            assert t["error_ml"] == pytest.approx(t["poured_ml"] - t["target_ml"])
        e = np.array([t["error_ml"] for t in d["trials"]])
        assert d["avg_ml"] == pytest.approx(e.mean())
        assert d["rmse_ml"] == pytest.approx(math.sqrt(np.mean(e**2)))
        assert d["std_ml"] == pytest.approx(e.std(ddof=1))  # sample std, as the paper
    # the F/T-fed controller pours close to the target in the default world
    assert all(abs(t["error_ml"]) < 25 for t in js["sources"]["ft"]["trials"])


def test_same_seed_for_every_source_per_trial(result):
    ft, az = result.sources["ft"].trials, result.sources["analytical-fz"].trials
    assert [t.seed for t in ft] == [t.seed for t in az] == [trial_seed(3, 0), trial_seed(3, 1)]
    assert ft[0].seed != ft[1].seed
    # different feedback, same world draws: the two sources do not pour identically
    assert ft[0].poured_ml != az[0].poured_ml


def test_round_trip_json(result):
    back = EvaluationResult.from_json(json.loads(json.dumps(result.to_json())))
    assert back.summary() == result.summary()
    assert back.trial_names == result.trial_names
    assert back.skipped == result.skipped


def test_worker_count_does_not_change_results(protocol, result):
    one = subset(protocol, 1)
    par = evaluate(None, one, sources=("ft", "analytical-fz"), seed=3, progress=False, workers=2)
    assert par.workers == 2
    for src in ("ft", "analytical-fz"):
        assert par.sources[src].trials[0].error_ml == result.sources[src].trials[0].error_ml


def test_a_shared_pool_gives_the_same_results_across_calls(protocol, result):
    """One pool's workers serve several calls (other seeds and controllers travel with each pour)."""
    from pourfeel.control.controller import ControllerParams
    from pourfeel.evaluation.runner import evaluation_pool

    one = subset(protocol, 1)
    fast = ControllerParams(stop="predictive", approach="fast")
    alone = evaluate(None, one, sources=("ft",), seed=4, progress=False, controller=fast)
    world = WorldConfig()
    with evaluation_pool(world, None, 2) as pool:
        first = evaluate(None, one, world, sources=("ft", "analytical-fz"), seed=3, progress=False, pool=pool)
        second = evaluate(None, one, world, sources=("ft", "analytical-fz"), seed=4, progress=False, pool=pool,
                          controller=fast)
        with pytest.raises(ValueError, match="another world"):
            evaluate(None, one, WorldConfig(truth_seed=8), sources=("ft",), progress=False, pool=pool)
    assert first.workers == second.workers == 2
    for src in ("ft", "analytical-fz"):
        assert first.sources[src].trials[0].error_ml == result.sources[src].trials[0].error_ml
    assert second.stop == "predictive" and second.approach == "fast"
    assert second.sources["ft"].trials[0].error_ml == alone.sources["ft"].trials[0].error_ml
    assert second.sources["ft"].trials[0].seed == trial_seed(4, 0)
    assert second.sources["ft"].trials[0].error_ml != first.sources["ft"].trials[0].error_ml
    with evaluation_pool(world, None, 1) as none:  # one worker: the calls pour in this process
        assert none is None


def _outcome(name: str, err: float | None, all_poured: bool = False) -> TrialOutcome:
    return TrialOutcome(name, 0, err, all_poured, "target_reached" if err is not None else "error",
                        0.0, None, 100.0, 200.0, None, 0.0, 0)


def test_source_statistics_skip_failed_trials():
    sr = SourceResult("ft", (_outcome("a", -2.0), _outcome("b", 4.0, True), _outcome("c", None)))
    assert sr.avg_ml == pytest.approx(1.0)
    assert sr.rmse_ml == pytest.approx(math.sqrt(10.0))
    assert sr.std_ml == pytest.approx(np.std([-2.0, 4.0], ddof=1))
    assert sr.summary()["failed"] == 1 and sr.n_all_poured == 1
    single = SourceResult("ft", (_outcome("a", 3.0),))
    assert single.std_ml is None and single.to_json()["std_ml"] is None


def test_bad_arguments(protocol):
    with pytest.raises(ConfigError, match="valid sources"):
        evaluate(None, protocol, sources=("scale",), progress=False)
    with pytest.raises(ConfigError, match="workers"):
        evaluate(None, protocol, sources=("ft",), progress=False, workers=0)
    with pytest.raises(ConfigError, match="seed"):
        trial_seed(-1, 0)


def test_grasp_offsets_and_subsets():
    world = WorldConfig()
    t = ProtocolTrial("x", 45, 200, 100, grasp=None, grasp_height_mm=5.0, grasp_offset_mm=-1.0)
    g = trial_grasp(t, world)
    trained = world.cell.grasps.trained
    assert g.height == pytest.approx(trained.height + 0.005)
    assert g.offset == pytest.approx(trained.offset - 0.001)
    novel = load_protocol("novel-locations")
    picked = subset(novel, 2, spread=True)
    assert [p.location for p in picked.trials] == ["novel_left", "novel_right"]
    assert [p.name for p in subset(load_protocol("table2"), 3).trials] == ["T1", "T2", "T3"]


def test_worker_counts_outside_one_to_four_per_core_are_refused():
    from pourfeel.evaluation.runner import check_workers, max_workers, usable_cores

    assert max_workers() == 4 * usable_cores()
    assert check_workers(1) == 1 and check_workers(max_workers()) == max_workers()
    for bad in (0, -3, max_workers() + 1, 2.0, True, "2"):
        with pytest.raises(ConfigError, match="--workers .* valid range is 1 .."):
            check_workers(bad, "--workers")
    with pytest.raises(ConfigError, match="valid range is 0 .. 2"):
        trial_seed(2**63, 0)


@pytest.mark.parametrize("height_mm", [40.0, 30.0, -40.0 - 15.1])
def test_a_grasp_off_this_cup_is_refused_before_any_pour(monkeypatch, height_mm):
    """grasp_height_mm inside the protocol's +-40 mm can still be off the default cup (or too low
    for the tilt): refused up front with the range this cup and pour pose allow."""
    from pourfeel.evaluation import runner

    def no_pour(*a, **k):
        raise AssertionError("a pour ran")

    monkeypatch.setattr(runner, "run_trial", no_pour)
    ok = ProtocolTrial("ok", 45, 220, 120, grasp=None, grasp_height_mm=10.0)
    bad = ProtocolTrial("high", 45, 220, 120, grasp=None, grasp_height_mm=max(height_mm, -40.0))
    proto = Protocol("p", (ok, bad))
    if height_mm < -40.0:  # inside the cup's range but outside the protocol's own: not this check
        runner.check_trial_grasps(proto, WorldConfig())
        return
    with pytest.raises(ConfigError, match=r"trial\[1\] 'high'.*valid for this cup and pour pose: \[-55.0, 23.2\] mm"):
        runner.evaluate(None, proto, WorldConfig(), sources=["ft"], progress=False)
    runner.check_trial_grasps(Protocol("p", (ok,)), WorldConfig())  # +10 mm fits
