"""The hybrid estimator: training, checkpoints and its feedback source."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pourfeel.data import schema
from pourfeel.errors import CheckpointError, PourfeelError
from pourfeel.estimators.hybrid import (
    FEATURES,
    HybridEstimator,
    HybridTrainConfig,
    fit_hybrid,
    load_hybrid,
    save_hybrid,
    trial_features,
)

# ---------------------------------------------------------------------- synthetic trials


def _trial(rng, rate, bias_gain):
    """A pour-shaped trial: 2 s still, tilt ramp, hold, return; ``ee_fz`` off by an error that
    depends on the tilt and the wrist velocity (as friction and moment leakage do)."""
    n = 1500
    t = np.arange(n) * 0.01
    tilt = np.clip((t - 2.0) * rate, 0.0, 1.3)
    tilt[t > 12.0] = np.maximum(0.0, 1.3 - (t[t > 12.0] - 12.0) * 1.0)
    state = np.where(t < 2.0, 0, np.where(t <= 12.0, 2, 3))
    vel = np.gradient(tilt, t)
    poured = 1.5 * np.clip(tilt - 0.6, 0.0, None) * (t <= 12.0) + 1.05 * (t > 12.0)
    afz = poured + bias_gain * (np.sin(tilt) + 0.5 * np.tanh(vel / 0.05)) + 0.003 * rng.normal(size=n)
    return {"wrist_pos": 1.8 + tilt, "wrist_vel": vel, "ee_fz": -afz,
            schema.STATE: state.astype(float), schema.TARGET: poured}


def _arrays(n_trials, seed=0):
    rng = np.random.default_rng(seed)
    xs, ys = [], []
    for _ in range(n_trials):
        tr = _trial(rng, rng.uniform(0.1, 0.3), 0.08)
        xs.append(trial_features(tr, rng.uniform(2.0, 3.4)))
        ys.append(tr[schema.TARGET])
    return np.concatenate(xs), np.concatenate(ys)


@pytest.fixture(scope="module")
def trained():
    train, val = _arrays(12, 0), _arrays(3, 1)
    est, rec = fit_hybrid(train, val, HybridTrainConfig(epochs=15, hidden=16), seed=3)
    return est, rec, val


def test_features_follow_the_wrist_from_its_rest_angle():
    rng = np.random.default_rng(0)
    tr = _trial(rng, 0.2, 0.0)
    x = trial_features(tr, 2.5)
    assert x.shape == (1500, len(FEATURES))
    assert np.allclose(x[:200, 1], 0.0) and x[:, 1].max() == pytest.approx(1.3)  # from the rest angle
    np.testing.assert_allclose(x[:, 0], -tr["ee_fz"])
    np.testing.assert_allclose(x[:, 2], tr["wrist_vel"])
    assert np.all(x[:, 4] == 2.5) and np.isnan(trial_features(tr)[:, 4]).all()
    with pytest.raises(Exception, match="before the tilt"):
        trial_features({**tr, schema.STATE: np.ones(1500)})


def test_training_learns_the_correction(trained):
    est, rec, (xv, yv) = trained
    afz_mse = float(np.mean((xv[:, 0] - yv) ** 2))
    mse = float(np.mean((est.predict(xv) - yv) ** 2))
    assert mse < 0.2 * afz_mse
    assert rec["val_loss_n2"] == pytest.approx(mse, rel=1e-3)


def test_zero_correction_is_analytical_fz(trained):
    est, _, (xv, _) = trained
    w = {k: np.array(v) for k, v in est.weights.items()}
    w["out.weight"][:] = 0.0
    w["out.bias"][:] = 0.0
    zero = HybridEstimator(est.arch, est.normalizer, w, est.residual_std)
    np.testing.assert_array_equal(zero.predict(xv[:50]), xv[:50, 0])
    assert zero.predict_one(xv[7]) == xv[7, 0]


def test_predict_one_equals_predict(trained):
    est, _, (xv, _) = trained
    np.testing.assert_allclose([est.predict_one(x) for x in xv[::97]], est.predict(xv[::97]), atol=1e-12)


def test_checkpoint_round_trips_through_safetensors(trained, tmp_path):
    est, _, (xv, _) = trained
    est.info.update({"seed": 3, "arm": "gen3"})
    save_hybrid(est, tmp_path / "hybrid")
    back = load_hybrid(tmp_path / "hybrid")
    np.testing.assert_array_equal(back.predict(xv), est.predict(xv))
    assert back.info["seed"] == 3 and back.arch == est.arch
    assert (tmp_path / "hybrid" / "model.safetensors").read_bytes()[:8] != b"\x80\x04"  # not a pickle


@pytest.mark.parametrize("field, value, needle", [
    ("residual_std", -1.0, "'residual_std'"),
    ("features", ["a"], "'features'"),
    ("kind", "tactile", "'kind'"),
    ("param_count", 3, "'param_count'"),
    ("architecture", {"hidden": 0, "layers": 2, "inputs": "analytical_fz_n"}, "'architecture.hidden'"),
    ("architecture", {"hidden": 8, "layers": 2, "inputs": "wrist_vel,analytical_fz_n"}, "'architecture'"),
    ("normalization", {"mean": [0.0], "std": [1.0]}, "'normalization.mean'"),
])
def test_broken_config_fields_are_one_clear_error(trained, tmp_path, field, value, needle):
    est, _, _ = trained
    d = save_hybrid(est, tmp_path / "hybrid")
    cfg = json.loads((d / "config.json").read_text())
    cfg[field] = value
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError) as exc:
        load_hybrid(d)
    assert needle in str(exc.value) and "\n" not in str(exc.value)


def test_weights_from_another_checkpoint_are_refused(trained, tmp_path):
    est, _, _ = trained
    d = save_hybrid(est, tmp_path / "hybrid")
    w = {k: np.array(v) for k, v in est.weights.items()}
    w["out.bias"][:] += 1.0
    other = save_hybrid(HybridEstimator(est.arch, est.normalizer, w, est.residual_std), tmp_path / "other")
    (d / "model.safetensors").write_bytes((other / "model.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match="SHA-256"):
        load_hybrid(d)


def test_models_folder_reads_the_hybrid_checkpoint(trained, tmp_path):
    from pourfeel.estimators.checkpoint import ModelsFolder

    est, _, _ = trained
    save_hybrid(est, tmp_path / "hybrid")
    folder = ModelsFolder(tmp_path)
    assert list(folder) == ["hybrid"]
    assert isinstance(folder["hybrid"], HybridEstimator)


# ------------------------------------------------------------------- in a simulated pour


@pytest.fixture(scope="module")
def zero_estimator(trained):
    est, _, _ = trained
    w = {k: np.array(v) for k, v in est.weights.items()}
    w["out.weight"][:] = 0.0
    w["out.bias"][:] = 0.0
    return HybridEstimator(est.arch, est.normalizer, w, est.residual_std)


def test_zero_correction_unfiltered_reads_as_analytical_fz_tick_by_tick(zero_estimator):
    from pourfeel.control.feedback import AnalyticalFzFeedback
    from pourfeel.control.hybrid import HybridFeedback
    from pourfeel.kinematics import EndEffectorWrench
    from pourfeel.sim.world import SimCell, SimRobot, WorldConfig

    cell = SimCell(WorldConfig(), source_ml=220.0, seed=1, tactile=False)
    robot = SimRobot(cell)
    wrench = EndEffectorWrench(cell.nominal).wrench
    hyb = HybridFeedback(zero_estimator, wrench, alpha=1.0, beta=0.0, source_n=2.2)
    afz = AnalyticalFzFeedback(wrench)
    cell.go_to_pour_pose()
    for fb in (hyb, afz):
        fb.reset()
    for k in range(250):
        if k == 20:
            for fb in (hyb, afz):
                fb.start_baseline()
        if k == 120:
            for fb in (hyb, afz):
                fb.freeze_baseline()
        snap = robot.read()
        a, b = hyb.update(snap), afz.update(snap)
        assert a.ok == b.ok and a.t == b.t
        if a.ok:
            assert a.value_n == b.value_n
        robot.command_wrist_velocity(0.3 if k > 120 else 0.0)
        robot.tick()
    assert hyb.baseline_frozen


def test_logged_pour_with_hybrid_feedback_matches_the_offline_features(trained):
    """The feedback's online readings are what the estimator gives on the logged trial's rows."""
    from pourfeel.control.hybrid import AlphaBetaFilter
    from pourfeel.pour import closed_loop_pour
    from pourfeel.units import ml_to_newton

    est, _, _ = trained
    assert "analytical_fz_rate" in est.arch.input_names
    res = closed_loop_pour(source_ml=220.0, target_ml=60.0, speed_mlps=45.0, feedback="hybrid",
                           models={"hybrid": est}, seed=2, log=True)
    assert res.outcome in ("target_reached", "source_empty", "max_tilt")
    tab = res.table
    online = np.asarray(tab["feedback_n"], dtype=float)
    x = trial_features(tab, ml_to_newton(220.0))
    raw = est.predict(x)
    ab = AlphaBetaFilter()
    offline = np.array([ab.update(v) for v in raw])  # the source filters its estimate
    offline[:50] = np.nan  # the filter's start-up (it starts at the freeze, the log a little earlier)
    live = np.isfinite(online) & np.isfinite(offline)
    assert live.sum() > 300
    assert np.all(np.isfinite(online[np.asarray(tab[schema.STATE]) == 2]))
    diff = np.abs(online[live] - offline[live])
    # the log stores float32: rounding only, no offset (a baseline or window mismatch shifts every row)
    assert np.median(diff) < 1e-3 and diff.max() < 1e-2  # [N]: 0.1 ml and 1 ml


def test_a_source_volume_reading_estimator_needs_the_request_s_volume(trained):
    from pourfeel.pour import make_feedback
    from pourfeel.sim.world import SimCell, WorldConfig

    cell = SimCell(WorldConfig(), source_ml=220.0, seed=0, tactile=False)
    assert "source_n" in trained[0].arch.input_names
    with pytest.raises(PourfeelError, match="source volume"):
        make_feedback("hybrid", cell, {"hybrid": trained[0]})
    assert make_feedback("hybrid", cell, {"hybrid": trained[0]}, source_ml=220.0).name == "hybrid"


def test_filter_follows_a_ramp_with_no_lag_and_cuts_noise():
    from pourfeel.control.hybrid import AlphaBetaFilter

    f = AlphaBetaFilter()
    k = np.arange(600)
    ramp = 0.05 + 0.004 * k  # 0.4 N/s at 100 Hz
    out = np.array([f.update(z) for z in ramp])
    assert abs(out[-1] - ramp[-1]) < 1e-9
    noise = np.random.default_rng(0).normal(0.0, 0.02, 4000)
    f.reset()
    filtered = np.array([f.update(z) for z in noise])[200:]
    assert filtered.std() < 0.5 * noise.std()
    f = AlphaBetaFilter(1.0, 0.0)
    assert [f.update(z) for z in noise[:20]] == list(noise[:20])
    with pytest.raises(Exception, match="gains"):
        AlphaBetaFilter(0.0, 0.1)


# ------------------------------------------------------------------------ pourfeel train


def test_train_all_trains_the_hybrid_source_and_keeps_it_when_unchanged(tmp_path):
    from pourfeel.data.campaign import CampaignParams, run_campaign
    from pourfeel.estimators.checkpoint import ModelsFolder
    from pourfeel.estimators.pipeline import KINDS, train_all
    from tests.data.fake_trials import fake_run_trial

    assert "hybrid" in KINDS  # trained by default
    run_campaign(tmp_path / "ds", CampaignParams(trials=6), fake_run_trial, workers=1, progress=False)
    first = train_all(tmp_path / "ds", tmp_path / "models", ["hybrid"], progress=False)
    assert first["estimators"]["hybrid"]["reused"] is False
    est = ModelsFolder(tmp_path / "models")["hybrid"]
    assert isinstance(est, HybridEstimator) and est.info["split"]["test"]
    again = train_all(tmp_path / "ds", tmp_path / "models", ["hybrid"], progress=False)
    assert again["estimators"]["hybrid"]["reused"] is True


def test_cli_train_pour_and_evaluate_with_the_hybrid_source(tmp_path):
    from typer.testing import CliRunner

    from pourfeel.cli import app

    def run(*args: str) -> tuple[int, str]:
        res = CliRunner().invoke(app, list(args))
        return res.exit_code, res.output

    data, models = tmp_path / "ds", tmp_path / "models"
    assert run("collect", "--out", str(data), "--trials", "3", "--workers", "1", "--json")[0] == 0
    code, o = run("train", "--data", str(data), "--out", str(models), "--estimators", "hybrid", "--json")
    assert code == 0, o
    assert (models / "hybrid" / "model.safetensors").is_file()
    code, o = run("pour", "--feedback", "hybrid", "--models", str(models), "--source-ml", "220",
                  "--target-ml", "80", "--json")
    assert code == 0, o
    res = json.loads(o)
    assert res["feedback"] == "hybrid" and res["outcome"] == "target_reached" and res["spilled_ml"] == 0.0
    proto = tmp_path / "p.toml"
    proto.write_text('[[trial]]\nname = "one"\nspeed_mlps = 45\nsource_ml = 220\ntarget_ml = 120\n'
                     'location = "novel_left"\n')
    code, o = run("evaluate", "--models", str(models), "--protocol", str(proto), "--sources", "hybrid", "--json")
    assert code == 0, o
    assert json.loads(o)["sources"]["hybrid"]["trials"][0]["error_ml"] is not None
