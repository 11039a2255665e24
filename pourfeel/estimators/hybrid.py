"""The ``hybrid`` estimator: a learned correction on top of the paper's Analytical Fz.

Not one of the paper's methods (those stay as they are): a source for a user who needs accuracy
at locations and grasps the campaign never visited. Its estimate is::

    poured = afz + s * net(normalised inputs)

with ``afz`` the Analytical Fz poured weight (``Fz_baseline - Fz`` of ``J^{+T} tau``) and ``net``
a small tanh MLP trained on the campaign's ``gt_poured_n - afz``: a model of the Analytical Fz's
own error (the wrist's friction and torque ripple, the moving liquid's moment leaking into Fz,
the arm's dynamics), which depends on how far and how fast the wrist turns and on how much
liquid the cup holds, not on where the arm is. With the output layer zeroed the estimate is exactly Analytical Fz. Every input is
one a robot has at pour time and none depends on where the receiver stands or how high the cup
is held:

================  ==========================================================================  ======
input             what                                                                        unit
================  ==========================================================================  ======
analytical_fz_n   Analytical Fz poured weight (vertical force: the same at any pose)           N
tilt_rad          wrist rotation since the baseline (the cup's tilt; not the absolute angle)   rad
wrist_vel         wrist velocity                                                              rad/s
analytical_fz_    the Analytical Fz's change over the last 100 ms, per second (how fast the    N/s
rate              weight changes: the stream's and the moving liquid's share of the error)
source_n          the weight of the source water as the pour request states it (with the      N
                  poured estimate it says how much the cup still holds, whose moment leaks)
================  ==========================================================================  ======

Left out on purpose, by measurement (see ``docs/hybrid.md``): the absolute joint angles and the
base-frame moments and horizontal forces the Proprioceptive estimator reads (at one trained
location they never change, so a network learns them as constants and goes wrong wherever they
differ; even their yaw-invariant combinations depend on the grasp height), and an outflow model of
the cup (what must have left at the largest tilt so far, from the container profile): it helps
offline on the campaign's F/T-fed pours, but a prior that ties the poured weight to the tilt
history is learned under the campaign's controller and biases the estimate once the estimate
itself drives the tilt.

Saved like the paper's estimators, as ``<models>/hybrid/model.safetensors`` + ``config.json``
(format ``pourfeel-estimator``, kind ``hybrid``); :func:`load_hybrid` checks every field and every
tensor and reports whatever is wrong in one :class:`CheckpointError` line.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pourfeel.config import Params, json_safe, param
from pourfeel.data import schema
from pourfeel.errors import CheckpointError, ConfigError, DatasetError, PourfeelError
from pourfeel.estimators.features import Normalizer, column

KIND = "hybrid"
FEATURES: tuple[str, ...] = ("analytical_fz_n", "tilt_rad", "wrist_vel", "analytical_fz_rate", "source_n")
RATE_ROWS = 10
"""Rows (ticks at 100 Hz) over which ``analytical_fz_rate`` is the difference quotient."""
"""The hybrid estimator's inputs, in network order (see the module docstring); a checkpoint
records the ones its correction reads (``architecture.inputs``, all of them by default)."""


@dataclass(frozen=True)
class HybridArch(Params):
    """The correction network: its inputs (a subset of :data:`FEATURES`) -> ``layers`` x ``hidden`` tanh -> 1."""

    hidden: int = param(32, lo=1, hi=1024, doc="width of each hidden layer")
    layers: int = param(2, lo=1, hi=4, doc="hidden layers")
    inputs: str = param(",".join(FEATURES), doc="comma-separated inputs of the correction, in FEATURES order")

    def validate(self) -> None:
        names = self.input_names
        bad = [n for n in names if n not in FEATURES]
        if not names or bad or len(set(names)) != len(names) or list(names) != sorted(names, key=FEATURES.index):
            raise ConfigError(f"hybrid inputs {self.inputs!r} must be distinct names among {list(FEATURES)}, "
                              "in that order")

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(n.strip() for n in self.inputs.split(",") if n.strip())

    def param_shapes(self) -> dict[str, tuple[int, ...]]:
        shapes: dict[str, tuple[int, ...]] = {}
        w = len(self.input_names)
        for i in range(self.layers):
            shapes[f"l{i}.weight"] = (self.hidden, w)
            shapes[f"l{i}.bias"] = (self.hidden,)
            w = self.hidden
        shapes["out.weight"] = (1, w)
        shapes["out.bias"] = (1,)
        return shapes

    def param_count(self) -> int:
        return sum(math.prod(s) for s in self.param_shapes().values())

    def to_json(self) -> dict[str, Any]:
        return {"hidden": self.hidden, "layers": self.layers, "inputs": self.inputs}


@dataclass(frozen=True)
class HybridTrainConfig(Params):
    """How the correction is trained (Adam on the MSE of the residual, step decay, best validation)."""

    epochs: int = param(40, lo=1, hi=100_000, unit="epochs", doc="passes over the training rows")
    batch_size: int = param(4096, lo=1, hi=10_000_000, unit="rows", doc="rows per Adam step")
    lr: float = param(3e-3, lo=1e-6, hi=1.0, doc="initial Adam learning rate")
    lr_step_epochs: int = param(10, lo=1, hi=100_000, unit="epochs", doc="halve the learning rate every k epochs")
    row_stride: int = param(1, lo=1, hi=100, unit="rows", doc="train on every k-th row of each trial (1: all)")
    hidden: int = param(32, lo=1, hi=1024, doc="width of each hidden layer")
    layers: int = param(2, lo=1, hi=4, doc="hidden layers")
    inputs: str = param(",".join(FEATURES), doc="comma-separated inputs of the correction, in FEATURES order")

    def to_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


# ------------------------------------------------------------------------------- features


def trial_features(trial: Any, source_n: float = float("nan")) -> np.ndarray:
    """The inputs of every row of a logged trial, shape ``(n, len(FEATURES))``, as online.

    ``source_n`` is the trial's requested source weight [N] (the campaign index records it); NaN
    leaves that column NaN, for a correction that does not read it.

    The tilt is the wrist angle minus its mean over the rows before the tilt starts (the wrist is
    still there, as during the baseline).
    """
    wrist = column(trial, "wrist_pos")
    n = wrist.shape[0]
    state = column(trial, schema.STATE)
    still = np.flatnonzero(state != 0)
    first = int(still[0]) if still.size else n
    if first == 0:
        raise DatasetError("trial has no row before the tilt to take the wrist's rest angle from")
    tilt = wrist - float(np.mean(wrist[:first]))
    afz = -column(trial, "ee_fz")
    rate = np.zeros(n)
    rate[RATE_ROWS:] = (afz[RATE_ROWS:] - afz[:-RATE_ROWS]) / (RATE_ROWS / schema.LOG_RATE_HZ)
    return np.stack([afz, tilt, column(trial, "wrist_vel"), rate, np.full(n, float(source_n))], axis=1)


# ------------------------------------------------------------------------------ estimator


class HybridEstimator:
    """Analytical Fz plus a learned correction: raw :data:`FEATURES` in, poured weight [N] out.

    Args:
        arch: network sizes.
        normalizer: input normalisation (fitted on the training split).
        weights: tensors named as :meth:`HybridArch.param_shapes`, float32.
        residual_std: the correction's scale [N] (the net predicts ``(y - afz) / residual_std``).
        info: training record.
    """

    kind = KIND
    features = FEATURES

    def __init__(self, arch: HybridArch, normalizer: Normalizer, weights: Mapping[str, Any],
                 residual_std: float = 1.0, info: Mapping[str, Any] | None = None):
        self._cols = np.array([FEATURES.index(n) for n in arch.input_names], dtype=np.intp)
        if normalizer.dim != self._cols.shape[0]:
            raise ConfigError(f"hybrid normaliser has {normalizer.dim} features, the network reads {self._cols.shape[0]}")
        if not (math.isfinite(residual_std) and residual_std > 0):
            raise ConfigError(f"hybrid residual_std must be finite and > 0, got {residual_std}")
        shapes = arch.param_shapes()
        if set(weights) != set(shapes):
            raise ConfigError(f"hybrid weights have tensors {sorted(weights)}; the network needs {sorted(shapes)}")
        w32: dict[str, np.ndarray] = {}
        for name, shape in shapes.items():
            v = weights[name]
            a = np.array(v.detach().cpu().numpy() if hasattr(v, "detach") else v, dtype=np.float32)
            if a.shape != shape:
                raise ConfigError(f"hybrid weight {name!r} has shape {a.shape}, expected {shape}")
            if not np.isfinite(a).all():
                raise ConfigError(f"hybrid weight {name!r} has non-finite values")
            a.setflags(write=False)
            w32[name] = a
        self.arch = arch
        self.normalizer = normalizer
        self.weights = w32
        self.residual_std = float(residual_std)
        self.info: dict[str, Any] = dict(info or {})
        self._layers = [(w32[f"l{i}.weight"].astype(np.float64), w32[f"l{i}.bias"].astype(np.float64))
                        for i in range(arch.layers)]
        self._wo = w32["out.weight"].astype(np.float64)[0]
        self._bo = float(w32["out.bias"][0])
        self._mean, self._std = normalizer.mean, normalizer.std

    @property
    def dim(self) -> int:
        return len(FEATURES)

    def correction(self, x: np.ndarray) -> np.ndarray:
        """The learned correction [N], shape ``(n,)``, for raw features ``(n, d)``."""
        h = (np.asarray(x, dtype=np.float64)[:, self._cols] - self._mean) / self._std
        for w, b in self._layers:
            h = np.tanh(h @ w.T + b)
        return (h @ self._wo + self._bo) * self.residual_std

    def predict(self, x: np.ndarray) -> np.ndarray:
        """Poured weight [N], shape ``(n,)``, from raw features of shape ``(n, len(FEATURES))``."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ConfigError(f"the hybrid estimator needs features of shape (n, {self.dim}), got {x.shape}")
        return x[:, 0] + self.correction(x)

    def predict_one(self, x: np.ndarray) -> float:
        """Poured weight [N] from one feature vector of shape ``(len(FEATURES),)`` (the 100 Hz path)."""
        h = (np.asarray(x, dtype=np.float64)[self._cols] - self._mean) / self._std
        for w, b in self._layers:
            h = np.tanh(w @ h + b)
        return float(x[0]) + (float(self._wo @ h) + self._bo) * self.residual_std

    def __repr__(self) -> str:
        return f"HybridEstimator(hidden={self.arch.hidden}, layers={self.arch.layers}, params={self.arch.param_count()})"


# ------------------------------------------------------------------------------- training


def gather(ds: Any, indices: Sequence[int]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per-trial features and targets of dataset ``ds``'s trials ``indices`` (non-finite rows dropped)."""
    cols = ["wrist_pos", "wrist_vel", "ee_fz", schema.STATE, schema.TARGET]
    xs, ys = [], []
    recs = {r.index: r for r in ds.trials()}
    for i in indices:
        tab = ds.read_trial(i, cols)
        x = trial_features(tab, float(recs[i].params.get("source_n", float("nan"))))
        y = column(tab, schema.TARGET)
        ok = np.isfinite(x).all(axis=1) & np.isfinite(y)
        xs.append(x[ok])
        ys.append(y[ok])
    return xs, ys


def fit_hybrid(train: tuple[np.ndarray, np.ndarray], val: tuple[np.ndarray, np.ndarray],
               config: HybridTrainConfig | None = None, seed: int = 0) -> tuple[HybridEstimator, dict[str, Any]]:
    """Train the correction on raw features ``(n, d)`` and targets ``(n,)`` [N]; keep the best-validation weights.

    Returns the estimator and a record (best epoch, validation MSE [N^2], seconds).
    """
    import torch

    cfg = config or HybridTrainConfig()
    x, y = (np.asarray(a, dtype=np.float64) for a in train)
    xv, yv = (np.asarray(a, dtype=np.float64) for a in val)
    if x.shape[0] == 0 or xv.shape[0] == 0:
        raise DatasetError(f"hybrid training needs rows in both sets; got {x.shape[0]} training and {xv.shape[0]} validation rows")
    arch = HybridArch(hidden=cfg.hidden, layers=cfg.layers, inputs=cfg.inputs)
    cols = [FEATURES.index(n) for n in arch.input_names]
    norm = Normalizer.fit(x[:, cols])
    r = y - x[:, 0]
    r_std = float(r.std()) if float(r.std()) > Normalizer.MIN_STD else 1.0
    g = torch.Generator().manual_seed(int(seed) & 0x7FFFFFFFFFFFFFFF)
    mods: list[Any] = []
    w = len(cols)
    for _ in range(arch.layers):
        mods += [torch.nn.Linear(w, arch.hidden), torch.nn.Tanh()]
        w = arch.hidden
    mods.append(torch.nn.Linear(w, 1))
    net = torch.nn.Sequential(*mods)
    with torch.no_grad():
        for p in net.parameters():  # PyTorch's default bounds, from our own generator
            fan_in = p.shape[1] if p.ndim == 2 else None
            bound = 1.0 / math.sqrt(fan_in) if fan_in else 1.0 / math.sqrt(max(1, p.shape[0]))
            p.uniform_(-bound, bound, generator=g)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        z = torch.tensor(norm.apply(x[:, cols]), dtype=torch.float32)
        t = torch.tensor(r / r_std, dtype=torch.float32)
        zv = torch.tensor(norm.apply(xv[:, cols]), dtype=torch.float32)
        rv = (yv - xv[:, 0]) / r_std
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
        sched = torch.optim.lr_scheduler.StepLR(opt, cfg.lr_step_epochs, 0.5)
        best = (math.inf, 0, copy.deepcopy(net.state_dict()))
        for epoch in range(1, cfg.epochs + 1):
            for idx in torch.randperm(z.shape[0], generator=g).split(cfg.batch_size):
                opt.zero_grad()
                loss = ((net(z[idx]).squeeze(-1) - t[idx]) ** 2).mean()
                loss.backward()
                opt.step()
            sched.step()
            with torch.no_grad():
                pv = net(zv).squeeze(-1).double().numpy()
            vl = float(np.mean((pv - rv) ** 2)) * r_std**2
            if vl < best[0]:
                best = (vl, epoch, copy.deepcopy(net.state_dict()))
    finally:
        torch.set_num_threads(threads)
    state = best[2]
    names = list(arch.param_shapes())
    tensors = {}
    for i in range(arch.layers):
        tensors[names[2 * i]] = state[f"{2 * i}.weight"]
        tensors[names[2 * i + 1]] = state[f"{2 * i}.bias"]
    tensors["out.weight"] = state[f"{2 * arch.layers}.weight"]
    tensors["out.bias"] = state[f"{2 * arch.layers}.bias"]
    record = {"best_epoch": best[1], "val_loss_n2": best[0], "train_seconds": time.perf_counter() - t0,
              "rows": {"train": int(x.shape[0]), "val": int(xv.shape[0])}}
    return HybridEstimator(arch, norm, tensors, r_std), record


def train_hybrid(dataset_dir: str | Path, seed: int = 0, config: HybridTrainConfig | None = None,
                 trials: int | None = None, dataset_fingerprint: str | None = None) -> HybridEstimator:
    """Train the hybrid estimator on a campaign folder, on the paper's seeded trial split.

    The split is :func:`pourfeel.estimators.training.split_trials` with the paper's counts and
    ``seed``, so the test trials are those of the paper's estimators trained with the same seed.
    """
    from pourfeel.data.dataset import Dataset
    from pourfeel.estimators.training import TrainConfig, split_trials

    cfg = config or HybridTrainConfig()
    ds = Dataset.open(dataset_dir)
    indices = [i for i in ds.completed_indices() if trials is None or i < trials]
    if len(indices) < 3:
        raise DatasetError(f"only {len(indices)} complete campaign trials in {ds.root}; the hybrid estimator needs "
                           "at least 3 (train / validation / test)")
    split = split_trials(indices, TrainConfig(), seed)
    world = (ds.info.config.get("world") or {}) if isinstance(ds.info.config, Mapping) else {}
    xs, ys = gather(ds, [int(i) for i in split.train])
    xv, yv = gather(ds, [int(i) for i in split.val])
    k = cfg.row_stride
    est, rec = fit_hybrid((np.concatenate([a[::k] for a in xs]), np.concatenate([a[::k] for a in ys])),
                          (np.concatenate(xv), np.concatenate(yv)), cfg, seed)
    import torch

    est.info.update({
        "seed": int(seed), "hybrid_config": cfg.to_json(), "split": split.to_json(),
        "dataset_fingerprint": dataset_fingerprint, **rec, "torch_version": torch.__version__,
        "arm": str(world.get("arm.name", "gen3")) if isinstance(world, Mapping) else "gen3",
    })
    return est


# ---------------------------------------------------------------------------- checkpoints


def save_hybrid(est: HybridEstimator, directory: str | Path) -> Path:
    """Write ``est`` as ``directory/model.safetensors`` + ``config.json`` (atomically, weights first)."""
    import safetensors.numpy

    from pourfeel.estimators.checkpoint import (
        CONFIG_FILE,
        FORMAT,
        FORMAT_VERSION,
        WEIGHTS_FILE,
        _write_atomic,
    )

    d = Path(directory)
    tensors = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in est.weights.items()}
    weights = safetensors.numpy.save(tensors, metadata={"format": FORMAT, "format_version": str(FORMAT_VERSION),
                                                        "kind": KIND})
    cfg = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "kind": KIND, "features": list(est.arch.input_names),
        "normalization": est.normalizer.to_json(), "residual_std": est.residual_std,
        "architecture": est.arch.to_json(), "param_count": est.arch.param_count(),
        "weights_sha256": hashlib.sha256(weights).hexdigest(), "training": dict(est.info),
    }
    text = json.dumps(json_safe(cfg), indent=2, allow_nan=False) + "\n"
    target = d
    try:
        d.mkdir(parents=True, exist_ok=True)
        target = d / WEIGHTS_FILE
        _write_atomic(target, weights)
        target = d / CONFIG_FILE
        _write_atomic(target, text.encode("utf-8"))
    except OSError as exc:
        raise CheckpointError(f"cannot write the hybrid checkpoint: {target}: {exc.strerror or exc}") from None
    return d


_TOP = ("format", "format_version", "kind", "features", "normalization", "residual_std", "architecture",
        "param_count", "weights_sha256")


def load_hybrid(directory: str | Path) -> HybridEstimator:
    """Read a checkpoint written by :func:`save_hybrid`, every field and tensor checked.

    Raises:
        CheckpointError: one line naming the file, the field and what would be valid.
    """
    from pourfeel.estimators.checkpoint import _describe, _read_weights, open_checkpoint

    cfg_path, w_path, cfg, f = open_checkpoint(directory)
    f.obj(cfg, "", _TOP, ("training",))
    f.string(cfg["kind"], "kind", [KIND])
    arch = f.params(cfg["architecture"], "architecture", HybridArch, required=True)
    feats = cfg["features"]
    if feats != list(arch.input_names):
        f.wrong("features", feats, f"the architecture's inputs {list(arch.input_names)}")
    d_in = len(arch.input_names)
    norm = f.obj(cfg["normalization"], "normalization", ["mean", "std"])
    mean = f.numbers(norm["mean"], "normalization.mean", d_in)
    std = f.numbers(norm["std"], "normalization.std", d_in, positive=True)
    r_std = f.number(cfg["residual_std"], "residual_std", positive=True)
    n = arch.param_count()
    if f.integer(cfg["param_count"], "param_count", 0) != n:
        f.fail("param_count", f"is {cfg['param_count']} but the architecture has {n} parameters", str(n))
    sha = f.string(cfg["weights_sha256"], "weights_sha256")
    if len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
        f.fail("weights_sha256", f"is {_describe(sha)}", "64 lowercase hex digits")
    info = f.obj(cfg.get("training", {}), "training", [], closed=False)
    for key in ("seed", "best_epoch"):
        if key in info:
            f.integer(info[key], f"training.{key}", 0 if key == "best_epoch" else None)
    for key in ("arm", "dataset_fingerprint"):
        if key in info and info[key] is not None:
            f.string(info[key], f"training.{key}")
    if "split" in info:
        f.obj(info["split"], "training.split", ["train", "val", "test"])
        for part in ("train", "val", "test"):
            f.trial_ids(info["split"][part], f"training.split.{part}")
    tensors = _read_weights(w_path, KIND, arch.param_shapes(), sha, cfg_path)
    try:
        return HybridEstimator(arch, Normalizer(np.asarray(mean), np.asarray(std)), tensors, float(r_std), info)
    except PourfeelError as exc:
        raise CheckpointError(f"{Path(directory)}: {exc}") from None


__all__ = ["FEATURES", "KIND", "HybridArch", "HybridEstimator", "HybridTrainConfig", "fit_hybrid", "gather",
           "load_hybrid", "save_hybrid", "train_hybrid", "trial_features"]
