"""Dataset folder in, models folder out: the ``pourfeel train`` pipeline.

Every requested estimator is trained on the same seeded trial split (so their test trials
coincide) and written as ``DIR/<kind>/model.safetensors`` + ``config.json``: the paper's three
with the paper's regime, the ``hybrid`` one (not the paper's, :mod:`pourfeel.estimators.hybrid`)
with its own. A checkpoint already in ``DIR`` that was trained with the same regime, seed and
data is kept.
Before any training, the estimators asked for and the models folder are checked (a folder
checkpoints cannot be written to is refused then, not after the training's work is done).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pourfeel.errors import ConfigError
from pourfeel.estimators.checkpoint import check_writable
from pourfeel.estimators.training import TrainConfig

KINDS = ("tactile", "proprioceptive", "multimodal", "hybrid")
PAPER_KINDS = ("tactile", "proprioceptive", "multimodal")
TACTILE_KINDS = ("tactile", "multimodal")


def dataset_arm(data: str | Path) -> str:
    """The arm a dataset was collected on (its recorded world's ``arm.name``; older datasets: gen3)."""
    from pourfeel.data.dataset import Dataset

    world = Dataset.open(data).info.config.get("world") or {}
    return str(world.get("arm.name", "gen3")) if isinstance(world, dict) else "gen3"


def kinds_for_arm(arm: str) -> tuple[str, ...]:
    """The estimators an arm's data can train: no tactile ones without BioTacs."""
    from pourfeel.sim.arms import arm_spec

    return KINDS if arm_spec(arm).has_tactile else tuple(k for k in KINDS if k not in TACTILE_KINDS)


def train_all(data: str | Path, out: str | Path, kinds: Sequence[str] = KINDS, *, epochs: int = 2000,
              seed: int = 0, config: TrainConfig | None = None, progress: bool = True,
              arm: str | None = None, workers: int = 1) -> dict[str, Any]:
    """Train ``kinds`` on the dataset at ``data``; write checkpoints under ``out``.

    ``workers``: the paper's estimators trained at once, one process each (the same weights).

    Returns a JSON-ready summary per estimator (best epoch, validation loss [N^2], seconds,
    rows, whether an existing checkpoint was reused).

    Raises:
        ConfigError: an unknown estimator kind (before anything runs).
        CheckpointError: ``out`` cannot take the checkpoints (before anything runs).
        DatasetError: ``data`` is not a usable dataset.
    """
    from pourfeel.evaluation.reproduce import train_models

    kinds = list(kinds)
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise ConfigError(f"unknown estimator(s) {bad or kinds}; valid estimators are {list(KINDS)}")
    data_arm = dataset_arm(data)
    if arm is not None and arm != data_arm:
        raise ConfigError(f"--arm {arm}: the dataset {data} was collected on the {data_arm} arm; train on it "
                          f"with --arm {data_arm}, or collect a dataset with --arm {arm}")
    refused = [k for k in kinds if k not in kinds_for_arm(data_arm)]
    if refused:
        raise ConfigError(f"estimator(s) {refused} need BioTac data, which the {data_arm} arm's dataset {data} "
                          f"does not have; valid estimators for it: {list(kinds_for_arm(data_arm))}")
    check_writable(out, kinds)
    cfg = dataclasses.replace(config or TrainConfig(), epochs=epochs)
    paper = [k for k in kinds if k in PAPER_KINDS]
    summary: dict[str, Any] = {}
    if paper:
        _, summary = train_models(data, out, epochs, seed, cfg, workers=workers, progress=progress, kinds=paper)
    if "hybrid" in kinds:
        summary["hybrid"] = train_hybrid_into(data, out, seed)
    return {"dataset": str(data), "models": str(out), "arm": data_arm,
            "estimators": {k: summary[k] for k in kinds}}


def train_hybrid_into(data: str | Path, out: str | Path, seed: int = 0, config: Any = None) -> dict[str, Any]:
    """Train (or keep, when its config, seed and data are unchanged) ``out/hybrid``; its summary."""
    from pourfeel.data.dataset import Dataset
    from pourfeel.errors import CheckpointError
    from pourfeel.estimators.hybrid import HybridTrainConfig, load_hybrid, save_hybrid, train_hybrid
    from pourfeel.evaluation.reproduce import dataset_fingerprint

    cfg = config or HybridTrainConfig()
    ds = Dataset.open(data)
    fp = dataset_fingerprint(ds)
    sub = Path(out) / "hybrid"
    est = None
    if sub.is_dir():
        try:
            old = load_hybrid(sub)
        except CheckpointError:
            old = None  # unreadable or foreign: train over it
        if old is not None and (old.info.get("hybrid_config"), old.info.get("seed"),
                                old.info.get("dataset_fingerprint")) == (cfg.to_json(), seed, fp):
            est = old
    reused = est is not None
    if est is None:
        est = train_hybrid(data, seed, cfg, dataset_fingerprint=fp)
        save_hybrid(est, sub)
    keys = ("best_epoch", "val_loss_n2", "rows", "train_seconds", "seed", "dataset_fingerprint", "hybrid_config")
    return {**{k: est.info.get(k) for k in keys}, "reused": reused}
