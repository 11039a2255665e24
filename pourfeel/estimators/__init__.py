"""The Tactile, Proprioceptive and Multimodal poured-weight estimators: features, networks,
training, checkpoints and offline metrics.

The names below load on first use: the simulator's kernels use :mod:`pourfeel.estimators.jit`
(the on-disk kernel cache), and importing it must not import PyTorch into every simulating
process."""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "load_estimator": "checkpoint", "load_models": "checkpoint", "save_estimator": "checkpoint",
    "save_models": "checkpoint", "KINDS": "features", "feature_names": "features",
    "Estimator": "networks", "TrainConfig": "training", "train_estimator": "training",
}

__all__ = [
    "KINDS", "Estimator", "TrainConfig", "feature_names", "load_estimator", "load_models",
    "save_estimator", "save_models", "train_estimator",
]


def __getattr__(name: str) -> Any:
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
