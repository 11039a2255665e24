import numpy as np
import pytest

from pourfeel.data import schema
from pourfeel.errors import ConfigError, DatasetError
from pourfeel.estimators.features import (
    KINDS,
    Normalizer,
    analytical_fz_poured,
    feature_names,
    gather_trials,
    row_features,
    synthetic_trials,
)


def test_feature_lists_follow_the_schema():
    assert feature_names("proprioceptive") == tuple(schema.WRIST + schema.EE_WRENCH)
    assert feature_names("tactile") == tuple(schema.BIOTAC + schema.WRIST)
    assert feature_names("multimodal") == tuple(schema.BIOTAC + schema.WRIST + schema.EE_WRENCH)
    assert [len(feature_names(k)) for k in KINDS] == [8, 40, 46]


def test_unknown_kind_lists_the_valid_ones():
    with pytest.raises(ConfigError, match="proprioceptive, tactile, multimodal"):
        feature_names("visual")


def test_gather_per_trial_tables_and_row_mapping_agree():
    trials = synthetic_trials(3, 50, seed=0)
    names = feature_names("proprioceptive")
    a = gather_trials(trials, names, trial_ids=["a", "b", "c"])
    rows = {c: np.concatenate([t[c] for t in trials]) for c in (*names, schema.TARGET)}
    rid = np.repeat(["a", "b", "c"], 50)
    b = gather_trials(rows, names, trial_ids=rid)
    assert a.ids == b.ids == ("a", "b", "c")
    for xa, xb in zip(a.features, b.features, strict=True):
        np.testing.assert_array_equal(xa, xb)
    assert a.features[0].shape == (50, 8)
    np.testing.assert_array_equal(a.features[1][:, 2], trials[1]["ee_fx"])


def test_a_row_mapping_with_interleaved_trials_gathers_by_first_appearance():
    trials = synthetic_trials(3, 20, seed=2)
    names = feature_names("proprioceptive")
    rows = {c: np.concatenate([t[c] for t in trials]) for c in (*names, schema.TARGET)}
    rid = np.repeat([7, 3, 7], 20)  # trial 7's rows in two blocks: not one run per trial
    arr = gather_trials(rows, names, trial_ids=rid)
    assert arr.ids == (7, 3)
    np.testing.assert_array_equal(arr.features[0][:, 2], np.concatenate([trials[0]["ee_fx"], trials[2]["ee_fx"]]))
    np.testing.assert_array_equal(arr.features[1][:, 2], trials[1]["ee_fx"])


def test_normalizer_on_many_rows_is_numpys_mean_std_and_division_bit_for_bit():
    # from 65 536 values on, fit and apply run compiled passes (where they agree with numpy)
    rng = np.random.default_rng(3)
    x = rng.normal(size=(20_000, 5)) * [1e-3, 1.0, 40.0, 1e4, 0.0] + [0.0, -2.0, 300.0, 1.0, 5.0]
    n = Normalizer.fit(x)
    std = x.std(axis=0)
    np.testing.assert_array_equal(n.mean, x.mean(axis=0))
    np.testing.assert_array_equal(n.std, np.where(std < Normalizer.MIN_STD, 1.0, std))
    np.testing.assert_array_equal(n.apply(x), (x - n.mean) / n.std)
    np.testing.assert_array_equal(n.apply(x[:, :]), n.apply(np.asfortranarray(x)))  # numpy's path


def test_non_finite_rows_are_dropped_and_counted():
    trials = synthetic_trials(2, 40, seed=1)
    trials[0]["ee_fz"][:3] = np.nan
    trials[1][schema.TARGET][-1] = np.inf
    arr = gather_trials(trials, feature_names("proprioceptive"))
    assert arr.dropped_rows == (3, 1)
    assert [len(y) for y in arr.targets] == [37, 39]
    assert all(np.isfinite(x).all() for x in arr.features)


def test_missing_column_and_bad_ids_are_dataset_errors():
    trials = synthetic_trials(2, 10, seed=0)
    del trials[1]["bt2_e07"]
    with pytest.raises(DatasetError, match="trial 1 has no column 'bt2_e07'"):
        gather_trials(trials, feature_names("tactile"))
    with pytest.raises(DatasetError, match="unique"):
        gather_trials(synthetic_trials(2, 10), feature_names("proprioceptive"), trial_ids=[4, 4])
    with pytest.raises(DatasetError, match="trial_ids"):
        gather_trials({"wrist_pos": np.zeros(3)}, ["wrist_pos"])


def test_normalizer_centres_scales_and_survives_constant_columns():
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.normal(3.0, 2.0, 1000), np.full(1000, 7.0)])
    n = Normalizer.fit(x)
    z = n.apply(x)
    np.testing.assert_allclose(z[:, 0].mean(), 0.0, atol=1e-12)
    np.testing.assert_allclose(z[:, 0].std(), 1.0, atol=1e-12)
    assert n.std[1] == 1.0 and n.mean[1] == 7.0  # constant column: centred, never divided by ~0
    assert Normalizer.from_json(n.to_json()) == n


def test_analytical_fz_is_minus_the_baseline_subtracted_fz():
    tr = {"ee_fz": np.array([0.0, -0.5, -1.25])}
    np.testing.assert_array_equal(analytical_fz_poured(tr), [0.0, 0.5, 1.25])


def test_row_features_orders_by_name():
    row = {"wrist_vel": 2.0, "wrist_pos": 1.0}
    np.testing.assert_array_equal(row_features(row, ["wrist_pos", "wrist_vel"]), [1.0, 2.0])
    with pytest.raises(DatasetError, match="ee_fx"):
        row_features(row, ["ee_fx"])


def test_synthetic_trials_are_seeded():
    a, b = synthetic_trials(2, 30, seed=5), synthetic_trials(2, 30, seed=5)
    np.testing.assert_array_equal(a[1]["bt1_e03"], b[1]["bt1_e03"])
    assert not np.array_equal(a[0]["bt1_e03"], synthetic_trials(2, 30, seed=6)[0]["bt1_e03"])


def test_pyarrow_tables_are_accepted():
    pa = pytest.importorskip("pyarrow")
    trials = synthetic_trials(2, 25, seed=3)
    tables = [pa.table(t) for t in trials]
    a = gather_trials(tables, feature_names("multimodal"), trial_ids=[10, 11])
    b = gather_trials(trials, feature_names("multimodal"), trial_ids=[10, 11])
    np.testing.assert_array_equal(a.features[1], b.features[1])
