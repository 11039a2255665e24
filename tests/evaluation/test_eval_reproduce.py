"""The reproduce pipeline wired end to end on a tiny campaign, and its resume of trained models."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pourfeel.errors import ConfigError
from pourfeel.evaluation import reproduce as rp

TINY = rp.ReproduceSizes(trials=3, epochs=2, table2_trials=1, novel_trials=1)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro")
    mp = pytest.MonkeyPatch()
    mp.setattr(rp, "QUICK", TINY)  # quick=True picks the module's QUICK sizes
    try:
        metrics = rp.reproduce(out, quick=True, workers=1, progress=False, sources=("ft", "proprioceptive"))
    finally:
        mp.undo()
    return out, metrics


def test_outputs_written(run):
    out, metrics = run
    for f in ("report.md", "metrics.json", "config.json", "dataset/meta/info.json",
              "models/proprioceptive/model.safetensors", "models/tactile/config.json",
              "models/multimodal/config.json"):
        assert (out / f).is_file(), f
    for p in metrics["paths"]["figures"].values():
        assert open(p, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert set(metrics["paths"]["figures"]) == {"fig3", "fig5", "pour", "errors_table2",
                                                "errors_novel-locations", "errors_novel-grasps"}


def test_metrics_layout(run):
    out, metrics = run
    m = json.loads((out / "metrics.json").read_text())
    assert m["mode"] == "quick" and m["protocol"] == "table2"
    for proto, first in (("table2", "T1"), ("novel-locations", "T1-novel_left"), ("novel-grasps", "T1-novel_high")):
        assert m[proto]["protocol"] == proto
        assert set(m[proto]["sources"]) == {"ft", "proprioceptive"}
        assert [t["name"] for t in m[proto]["sources"]["ft"]["trials"]] == [first]
    assert set(m["sources"]) == {"ft", "proprioceptive"}
    assert {"avg_ml", "rmse_ml", "std_ml"} <= set(m["sources"]["ft"])
    assert set(m["offline"]["scores"]) == {"analytical_fz", "proprioceptive", "tactile", "multimodal"}
    assert len(m["offline"]["test_trials"]) == 1  # proportional split of 3 trials: 1 / 1 / 1
    assert m["dataset"]["trials"] == 3
    assert m["training"]["tactile"]["train_config"]["epochs"] == 2
    assert {"collect", "train", "offline", "figures", "total"} <= set(m["timings_s"])
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["campaign"]["trials"] == 3 and cfg["training"]["epochs"] == 2 and cfg["world"]
    report = (out / "report.md").read_text()
    assert "## Table I" in report and "## Table III" in report and "figures/fig5_tactile_variability.png" in report


def test_trained_models_are_reused(run):
    out, metrics = run
    assert not any(v["reused"] for v in metrics["training"].values())
    models, summary = rp.train_models(out / "dataset", out / "models", epochs=2, seed=0, progress=False)
    assert all(v["reused"] for v in summary.values())
    est = models["proprioceptive"]
    from pourfeel.estimators.checkpoint import load_estimator

    saved = load_estimator(out / "models" / "proprioceptive")
    assert all(np.array_equal(est.weights[k], saved.weights[k]) for k in saved.weights)


def test_side_by_side_training_gives_the_same_weights(run, tmp_path):
    """Two worker processes train two kinds at once; each kind's weights equal one process's."""
    out, _ = run
    from pourfeel.estimators.hybrid import HybridTrainConfig

    kinds = ("proprioceptive", "tactile")
    hyb = HybridTrainConfig(epochs=2)
    one, _ = rp.train_models(out / "dataset", tmp_path / "one", epochs=3, seed=1, progress=False,
                             kinds=kinds, workers=1, hybrid=hyb)
    two, summary = rp.train_models(out / "dataset", tmp_path / "two", epochs=3, seed=1, progress=False,
                                   kinds=kinds, workers=2, hybrid=hyb)
    assert set(two) == {*kinds, "hybrid"} and not any(v["reused"] for v in summary.values())
    assert summary["hybrid"]["hybrid_config"]["epochs"] == 2
    for k in kinds:
        assert (tmp_path / "two" / k / "model.safetensors").is_file()
        assert one[k].weights.keys() == two[k].weights.keys()
        for name in one[k].weights:
            assert np.array_equal(one[k].weights[name], two[k].weights[name]), (k, name)
        assert one[k].info["best_epoch"] == two[k].info["best_epoch"]
    assert one["hybrid"].weights.keys() == two["hybrid"].weights.keys()
    for name in one["hybrid"].weights:
        assert np.array_equal(one["hybrid"].weights[name], two["hybrid"].weights[name]), ("hybrid", name)


def test_sizes_validated():
    assert (rp.QUICK.trials, rp.QUICK.epochs, rp.QUICK.table2_trials, rp.QUICK.novel_trials) == (24, 100, 4, 2)
    assert (rp.FULL.trials, rp.FULL.epochs) == (250, 2000)
    with pytest.raises(ConfigError, match="at least 3"):
        rp.ReproduceSizes(trials=2)
    with pytest.raises(ConfigError, match="epochs"):
        rp.ReproduceSizes(epochs=0)


def test_a_bad_run_folder_or_worker_count_is_refused_before_any_work(tmp_path, monkeypatch):
    from pourfeel.outputs import OutputError

    def no_work(*a, **k):
        raise AssertionError("the campaign started")

    monkeypatch.setattr(rp, "collect", no_work)
    (tmp_path / "afile").write_text("keep\n")
    (tmp_path / "clash").mkdir()
    (tmp_path / "clash" / "report.md").mkdir()  # a folder where the report goes
    (tmp_path / "clash2" / "figures").mkdir(parents=True)
    (tmp_path / "clash2" / "figures" / "fig5_tactile_variability.png").mkdir()
    for out, match in ((tmp_path / "afile", "is a file"), (tmp_path / "afile" / "run", "is a file, not a folder"),
                       (tmp_path / "clash", "report.md is a folder"), (tmp_path / "clash2", "fig5"),
                       ("/proc/pourfeel-test/run", "cannot write in")):
        with pytest.raises(OutputError, match=match):
            rp.reproduce(out, quick=True, workers=1, progress=False)
    assert (tmp_path / "afile").read_text() == "keep\n"
    for workers in (0, -1, 10**6, True):  # 0 is refused, not silently replaced by the core count
        with pytest.raises(ConfigError, match="workers"):
            rp.reproduce(tmp_path / "ok", quick=True, workers=workers, progress=False)
    with pytest.raises(ConfigError, match="valid sources"):
        rp.reproduce(tmp_path / "ok", quick=True, workers=1, progress=False, sources=("scale",))
    assert not (tmp_path / "ok").exists()


def test_training_refuses_a_dataset_with_a_bad_trial_file(run, tmp_path):
    """A damaged trial file must not silently shrink the campaign (and move the split)."""
    import shutil

    from pourfeel.errors import DatasetError

    out, _ = run
    ds = tmp_path / "dataset"
    shutil.copytree(out / "dataset", ds)
    victim = sorted((ds / "data").rglob("trial_*.parquet"))[1]
    victim.write_bytes(victim.read_bytes()[:200])  # truncated
    before = victim.read_bytes()
    with pytest.raises(DatasetError, match=r"1 bad trial file.*pourfeel collect"):
        rp.train_models(ds, tmp_path / "models", epochs=2, seed=0, progress=False)
    assert victim.read_bytes() == before and not (tmp_path / "models").exists()
