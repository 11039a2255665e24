"""The whole pipeline on the FR3, tiny: campaign (no BioTac data), training (Proprioceptive only;
tactile kinds and a wrong --arm refused), closed-loop evaluation and the report."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("franky_sim")

from pourfeel.data.dataset import Dataset  # noqa: E402
from pourfeel.errors import ConfigError  # noqa: E402
from pourfeel.estimators.pipeline import dataset_arm, kinds_for_arm, train_all  # noqa: E402
from pourfeel.evaluation import reproduce as rp  # noqa: E402
from pourfeel.sim.world import load_world  # noqa: E402

TINY = rp.ReproduceSizes(trials=3, epochs=2, table2_trials=1, novel_trials=1)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro_fr3")
    metrics = rp.reproduce(out, world=load_world(None, arm="fr3"), sizes=TINY, workers=1, progress=False)
    return out, metrics


def test_fr3_reproduction_trains_proprioceptive_and_evaluates_what_the_arm_has(run):
    out, metrics = run
    assert metrics["arm"] == "fr3"
    assert set(metrics["training"]) == {"proprioceptive"}
    assert set(metrics["sources"]) == {"analytical-fz", "proprioceptive", "ft"}
    for proto in ("table2", "novel-locations", "novel-grasps"):
        for src, res in metrics[proto]["sources"].items():
            assert all(np.isfinite(t["error_ml"]) for t in res["trials"]), (proto, src)
    assert not (out / "figures" / "fig5_tactile_variability.png").exists()
    report = (out / "report.md").read_text()
    assert "Arm: fr3" in report and "Proprioceptive" in report
    assert json.loads((out / "config.json").read_text())["world"]["arm.name"] == "fr3"


def test_fr3_dataset_has_no_tactile_data_and_refuses_tactile_training(run, tmp_path):
    out, _ = run
    data = out / "dataset"
    assert dataset_arm(data) == "fr3" and kinds_for_arm("fr3") == ("proprioceptive", "hybrid")
    arrays, _ = Dataset.open(data).load_arrays(["bt1_e01", "ee_fz"], indices=[0])
    assert np.isnan(arrays["bt1_e01"]).all() and np.isfinite(arrays["ee_fz"]).all()
    with pytest.raises(ConfigError, match="BioTac.*fr3.*proprioceptive"):
        train_all(data, tmp_path / "m", ["tactile"], epochs=2, progress=False)
    with pytest.raises(ConfigError, match="collected on the fr3 arm"):
        train_all(data, tmp_path / "m", ["proprioceptive"], epochs=2, progress=False, arm="gen3")


def test_reproduce_refuses_tactile_sources_on_the_fr3(tmp_path):
    with pytest.raises(ConfigError, match="fr3"):
        rp.reproduce(tmp_path / "r", world=load_world(None, arm="fr3"), sizes=TINY, workers=1, progress=False,
                     sources=("tactile", "ft"))


def test_fr3_checkpoints_record_their_arm_and_are_refused_on_the_gen3(run):
    from pourfeel.pour import closed_loop_pour, load_models_dir

    out, _ = run
    models = load_models_dir(out / "models")
    assert models["proprioceptive"].info["arm"] == "fr3"
    r = closed_loop_pour(load_world(None, arm="fr3"), source_ml=220.0, target_ml=100.0, speed_mlps=30.0,
                         feedback="proprioceptive", models=models)
    assert r.outcome in ("target_reached", "source_empty", "max_tilt")
    with pytest.raises(ConfigError, match="trained on fr3 data.*gen3"):
        closed_loop_pour(load_world(None), source_ml=220.0, target_ml=100.0, speed_mlps=30.0,
                         feedback="proprioceptive", models=models)
