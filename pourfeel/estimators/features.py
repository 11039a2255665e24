"""Estimator inputs: which columns each estimator reads, trial gathering, and normalisation.

The three learned estimators of the paper read the schema's feature lists in schema order:

=================  =============================================  ====
kind               columns (pourfeel.data.schema)                 d
=================  =============================================  ====
proprioceptive     WRIST + EE_WRENCH                              8
tactile            BIOTAC (finger 1 then 2) + WRIST               40
multimodal         BIOTAC + WRIST + EE_WRENCH                     46
=================  =============================================  ====

Trials are accepted as anything indexable by column name that yields an array (a
``dict[str, np.ndarray]``, a pyarrow Table, ...), so this module does not depend on the dataset
reader's API.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pourfeel.data import schema
from pourfeel.errors import ConfigError, DatasetError

KINDS: tuple[str, ...] = ("proprioceptive", "tactile", "multimodal")
"""The three learned estimators, in the paper's order of increasing input."""

FEATURES: dict[str, tuple[str, ...]] = {
    "proprioceptive": tuple(schema.PROPRIOCEPTIVE_FEATURES),
    "tactile": tuple(schema.TACTILE_FEATURES),
    "multimodal": tuple(schema.MULTIMODAL_FEATURES),
}

TrialId = int | str
"""A trial's identity as the dataset names it (an index or a name); must be JSON-serialisable."""


def check_kind(kind: str) -> str:
    """Return ``kind`` if it names an estimator, else raise :class:`ConfigError` listing the valid ones."""
    if kind not in FEATURES:
        raise ConfigError(f"unknown estimator kind {kind!r}; valid kinds are: {', '.join(KINDS)}")
    return kind


def feature_names(kind: str) -> tuple[str, ...]:
    """The input columns of estimator ``kind``, in the order the network reads them."""
    return FEATURES[check_kind(kind)]


def row_features(row: Mapping[str, float], names: Sequence[str]) -> np.ndarray:
    """One feature vector, shape ``(len(names),)`` float64, from a row mapping column -> value."""
    try:
        return np.array([float(row[n]) for n in names], dtype=np.float64)
    except KeyError as exc:
        raise DatasetError(f"row has no column {exc.args[0]!r}; the features need: {list(names)}") from None


@dataclass(frozen=True)
class TrialArrays:
    """Per-trial feature matrices and targets, aligned with ``ids``.

    Attributes:
        ids: trial ids, unique.
        features: one ``(n_i, d)`` float64 array per trial, columns in ``names`` order.
        targets: one ``(n_i,)`` float64 array per trial [N].
        names: the feature column names.
        dropped_rows: rows removed because a feature or the target was not finite, per trial.
    """

    ids: tuple[TrialId, ...]
    features: tuple[np.ndarray, ...]
    targets: tuple[np.ndarray, ...]
    names: tuple[str, ...]
    dropped_rows: tuple[int, ...]

    def __len__(self) -> int:
        return len(self.ids)

    def select(self, ids: Sequence[TrialId]) -> TrialArrays:
        """The subset with the given ids, in that order."""
        pos = {t: i for i, t in enumerate(self.ids)}
        missing = [t for t in ids if t not in pos]
        if missing:
            raise DatasetError(f"trial id(s) {missing[:5]} are not in the data; it holds {len(self.ids)} trials")
        idx = [pos[t] for t in ids]
        return TrialArrays(
            tuple(ids),
            tuple(self.features[i] for i in idx),
            tuple(self.targets[i] for i in idx),
            self.names,
            tuple(self.dropped_rows[i] for i in idx),
        )

    def stacked(self) -> tuple[np.ndarray, np.ndarray]:
        """All rows: features ``(sum n_i, d)`` and targets ``(sum n_i,)``."""
        d = len(self.names)
        if not self.ids:
            return np.zeros((0, d)), np.zeros(0)
        return np.concatenate(self.features, axis=0), np.concatenate(self.targets)

    @property
    def rows(self) -> int:
        return int(sum(len(y) for y in self.targets))


def column(trial: Any, name: str, where: str = "trial") -> np.ndarray:
    """Column ``name`` of a trial table as a 1-D float64 array; DatasetError naming ``where`` if absent."""
    try:
        col = trial[name]
    except (KeyError, IndexError, TypeError):
        col = None
    if col is None:
        raise DatasetError(f"{where} has no column {name!r}")
    arr = np.asarray(col, dtype=np.float64)
    if arr.ndim != 1:
        raise DatasetError(f"{where} column {name!r} must be 1-D, got shape {arr.shape}")
    return arr


def _check_ids(ids: Sequence[Any], n: int) -> tuple[TrialId, ...]:
    if len(ids) != n:
        raise DatasetError(f"got {len(ids)} trial ids for {n} trials")
    out: list[TrialId] = []
    for t in ids:
        if isinstance(t, np.integer):
            t = int(t)
        if isinstance(t, bool) or not isinstance(t, (int, str)):
            raise DatasetError(f"trial id {t!r} must be an int or a str")
        out.append(t)
    if len(set(out)) != len(out):
        dup = sorted({str(t) for t in out if out.count(t) > 1})
        raise DatasetError(f"trial ids must be unique; repeated: {dup[:5]}")
    return tuple(out)


def gather_trials(
    trials: Sequence[Any] | Mapping[str, Any],
    names: Sequence[str],
    target: str = schema.TARGET,
    trial_ids: Sequence[TrialId] | np.ndarray | None = None,
) -> TrialArrays:
    """Gather feature matrices and targets per trial.

    Args:
        trials: either a sequence with one table per trial (anything with ``trial[column]`` ->
            1-D array: ``dict[str, np.ndarray]``, pyarrow Table, ...), or one mapping column ->
            array over all rows, in which case ``trial_ids`` is the per-row trial id (shape
            ``(n_rows,)``).
        names: feature columns, in network order.
        target: target column (default the paper's ground truth, ``gt_poured_n``) [N].
        trial_ids: for a sequence, one id per trial (default ``0..len-1``); for a row mapping,
            one id per row (required). Trial order follows first appearance.

    Rows with a non-finite feature or target are dropped (the logger writes NaN where a window is
    still empty); the count per trial is kept in ``dropped_rows``.

    Raises:
        DatasetError: a missing column, ids that do not fit, or no rows at all.
    """
    names = tuple(names)
    columns = (*names, target)
    if isinstance(trials, Mapping):
        if trial_ids is None:
            raise DatasetError("a column mapping over all rows needs trial_ids, one per row")
        rid = np.asarray(trial_ids)
        cols = {c: column(trials, c, "the row mapping") for c in columns}
        for c, a in cols.items():
            if a.shape != rid.shape:
                raise DatasetError(f"column {c!r} has {a.shape[0]} rows but trial_ids has {rid.shape[0]}")
        runs = _contiguous_runs(rid)
        if runs is not None:  # each trial's rows in one block (a dataset's load): slices, not masks
            run_ids, bounds = runs
            tables = [{c: a[b0:b1] for c, a in cols.items()} for b0, b1 in zip(bounds[:-1], bounds[1:], strict=True)]
            return gather_trials(tables, names, target, run_ids)
        order: dict[Any, None] = dict.fromkeys(rid.tolist())
        tables = []
        for t in order:
            mask = rid == t
            tables.append({c: a[mask] for c, a in cols.items()})
        return gather_trials(tables, names, target, list(order))
    if isinstance(trials, (str, bytes)) or not isinstance(trials, Sequence):
        raise DatasetError("trials must be a sequence of per-trial tables or a column mapping with trial_ids")
    ids = _check_ids(list(range(len(trials))) if trial_ids is None else list(trial_ids), len(trials))
    feats: list[np.ndarray] = []
    targs: list[np.ndarray] = []
    dropped: list[int] = []
    for tid, trial in zip(ids, trials, strict=True):
        where = f"trial {tid!r}"
        cols = [column(trial, c, where) for c in columns]
        n = cols[0].shape[0]
        for c, a in zip(columns, cols, strict=True):
            if a.shape[0] != n:
                raise DatasetError(f"{where}: column {c!r} has {a.shape[0]} rows, expected {n}")
        m = np.stack(cols, axis=1) if cols else np.zeros((n, 0))
        ok = np.isfinite(m).all(axis=1)
        dropped.append(int(n - ok.sum()))
        m = m[ok]
        feats.append(np.ascontiguousarray(m[:, :-1]))
        targs.append(np.ascontiguousarray(m[:, -1]))
    return TrialArrays(ids, tuple(feats), tuple(targs), names, tuple(dropped))


def _contiguous_runs(rid: np.ndarray) -> tuple[list[Any], list[int]] | None:
    """The trial ids of ``rid``'s runs of equal ids and the runs' bounds, where every id has one
    run (each trial's rows together, as a dataset loads them); None otherwise."""
    if rid.ndim != 1 or rid.shape[0] == 0:
        return None
    starts = np.flatnonzero(rid[1:] != rid[:-1]) + 1
    bounds = [0, *starts.tolist(), int(rid.shape[0])]
    ids = rid[np.asarray(bounds[:-1])].tolist()
    if len(set(ids)) != len(ids):
        return None
    return ids, bounds


def _column_mean_std(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x.mean(axis=0)`` and ``x.std(axis=0)`` of a C-ordered float64 ``(n, d)`` in two passes
    over the rows, with numpy's arithmetic: each column summed row after row, divided by n; the
    deviations squared and summed the same way, divided by n, square-rooted."""
    n, d = x.shape
    s = np.zeros(d)
    for r in range(n):
        for c in range(d):
            s[c] += x[r, c]
    mean = s / n
    q = np.zeros(d)
    for r in range(n):
        for c in range(d):
            e = x[r, c] - mean[c]
            q[c] += e * e
    return mean, np.sqrt(q / n)


def _column_apply(x: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """``(x - mean) / std`` of a C-ordered float64 ``(n, d)``, in one pass."""
    n, d = x.shape
    out = np.empty((n, d))
    for r in range(n):
        for c in range(d):
            out[r, c] = (x[r, c] - mean[c]) / std[c]
    return out


@functools.cache
def _normalizer_kernels() -> tuple[Any, Any] | None:
    """:func:`_column_mean_std` and :func:`_column_apply` compiled (numba, the checked on-disk
    cache), or None where they are not the same as numpy's in every bit on a few arrays
    (checked once per process). On a campaign's 540 000 x 46 training rows numpy's temporaries
    make fitting and applying take ~3 s each; the compiled passes ~0.1 s."""
    try:
        import numba

        from pourfeel.estimators.jit import cache_in_checked_folder
    except ImportError:  # pragma: no cover - numba is a core dependency
        return None
    fit = numba.njit(nogil=True, cache=False, error_model="numpy")(_column_mean_std)
    apply = numba.njit(nogil=True, cache=False, error_model="numpy")(_column_apply)
    for disp in (fit, apply):
        cache_in_checked_folder(disp)
    rng = np.random.default_rng(0)
    for n, d, scale in ((2, 1, 1.0), (7, 3, 1e-3), (1000, 46, 50.0), (4099, 8, 1e4)):
        x = rng.normal(size=(n, d)) * scale + rng.normal(size=d) * scale
        mean, std = fit(x)
        want_mean, want_std = x.mean(axis=0), x.std(axis=0)
        if not (np.array_equal(mean, want_mean) and np.array_equal(std, want_std)
                and np.array_equal(apply(x, want_mean, want_std), (x - want_mean) / want_std)):
            return None
    return fit, apply


def _compiled_for(x: np.ndarray) -> tuple[Any, Any] | None:
    if x.ndim != 2 or x.dtype != np.float64 or not x.flags.c_contiguous or x.shape[0] * x.shape[1] < 1 << 16:
        return None
    return _normalizer_kernels()


@dataclass(frozen=True)
class Normalizer:
    """Per-feature affine normalisation ``z = (x - mean) / std``.

    Fitted on the training split only. A feature whose std is below ``MIN_STD`` (a constant
    column, a dead electrode) gets std 1, so it is only centred and never divides by ~0.

    Attributes:
        mean: shape ``(d,)``, in the feature's unit.
        std: shape ``(d,)``, in the feature's unit, > 0.
    """

    mean: np.ndarray
    std: np.ndarray

    MIN_STD = 1e-6

    def __post_init__(self) -> None:
        mean = np.asarray(self.mean, dtype=np.float64).reshape(-1)
        std = np.asarray(self.std, dtype=np.float64).reshape(-1)
        if mean.shape != std.shape:
            raise ConfigError(f"normaliser mean has shape {mean.shape} but std has {std.shape}")
        if not (np.isfinite(mean).all() and np.isfinite(std).all() and (std > 0).all()):
            raise ConfigError("normaliser mean must be finite and std finite and > 0")
        mean.setflags(write=False)
        std.setflags(write=False)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "std", std)

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    @classmethod
    def fit(cls, x: np.ndarray) -> Normalizer:
        """Mean and population std of each column of ``x`` (shape ``(n, d)``, n >= 1)."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] == 0:
            raise DatasetError(f"cannot fit a normaliser on data of shape {x.shape}; need (n >= 1, d)")
        kern = _compiled_for(x)
        mean, std = kern[0](x) if kern is not None else (x.mean(axis=0), x.std(axis=0))
        std = np.where(std < cls.MIN_STD, 1.0, std)
        return cls(mean, std)

    @classmethod
    def identity(cls, d: int) -> Normalizer:
        return cls(np.zeros(d), np.ones(d))

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Normalised copy of ``x`` (shape ``(..., d)``), float64."""
        x = np.asarray(x, dtype=np.float64)
        kern = _compiled_for(x)
        if kern is not None and x.shape[1] == self.mean.shape[0]:
            return kern[1](x, self.mean, self.std)
        return (x - self.mean) / self.std

    def to_json(self) -> dict[str, list[float]]:
        return {"mean": [float(v) for v in self.mean], "std": [float(v) for v in self.std]}

    @classmethod
    def from_json(cls, d: Any) -> Normalizer:
        if not isinstance(d, Mapping) or "mean" not in d or "std" not in d:
            raise ConfigError("a normaliser needs 'mean' and 'std' lists")
        return cls(np.asarray(d["mean"], dtype=np.float64), np.asarray(d["std"], dtype=np.float64))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Normalizer):
            return NotImplemented
        return bool(np.array_equal(self.mean, other.mean) and np.array_equal(self.std, other.std))

    __hash__ = None  # type: ignore[assignment]


def analytical_fz_poured(trial: Any) -> np.ndarray:
    """The paper's "Analytical Fz" estimate of the poured weight [N], shape ``(n,)``.

    The wrench ``J^{+T} tau`` carries the payload's weight as +Fz (see
    :class:`pourfeel.control.feedback.AnalyticalFzFeedback`), so the poured weight is
    ``Fz_baseline - Fz``. The logged ``ee_fz`` is already baseline-subtracted
    (``Fz - Fz_baseline``), hence poured = ``-ee_fz``.
    """
    return -column(trial, "ee_fz", "trial")


def synthetic_trials(
    n_trials: int,
    rows_per_trial: int = 400,
    seed: int = 0,
    noise: float = 0.02,
) -> list[dict[str, np.ndarray]]:
    """Pour-shaped synthetic trials for tests and benchmarks (not physics).

    Each trial: the wrist tilts up at a trial-specific speed, liquid starts leaving at an onset
    angle, the poured weight ramps up and saturates at a random target [N], the wrist returns.
    EE forces, BioTac electrodes and ``ee_fz`` are smooth functions of the held weight and tilt
    plus Gaussian noise, so all three estimators can learn the target. Every column of
    :data:`pourfeel.data.schema.ALL_COLUMNS` that the estimators or metrics read is present.
    """
    rng = np.random.default_rng(seed)
    mix = rng.normal(size=(38, 3))  # how each electrode sees (held weight, tilt, 1)
    out = []
    for _ in range(n_trials):
        n = rows_per_trial
        t = np.arange(n) / schema.LOG_RATE_HZ
        duration = t[-1] if n > 1 else 1.0
        target = rng.uniform(0.8, 2.5)  # [N]
        onset = rng.uniform(0.15, 0.35) * duration
        rate = target / (rng.uniform(0.25, 0.45) * duration)  # [N/s]
        poured = np.clip((t - onset) * rate, 0.0, target)
        stop = onset + target / rate
        tilt_max = rng.uniform(1.2, 1.9)
        up = np.clip(t / max(stop, 1e-9), 0.0, 1.0) * tilt_max
        back = np.clip((t - stop) / (0.2 * duration), 0.0, 1.0)
        pos = up * (1.0 - back)
        vel = np.gradient(pos, t) if n > 1 else np.zeros(n)
        held = 3.0 - poured
        tr: dict[str, np.ndarray] = {schema.TIME: t}
        tr["wrist_pos"] = pos + noise * rng.normal(size=n) * 0.1
        tr["wrist_vel"] = vel + noise * rng.normal(size=n)
        tr["ee_fx"] = 0.2 * np.sin(pos) * held + noise * rng.normal(size=n)
        tr["ee_fy"] = 0.1 * np.cos(pos) * poured + noise * rng.normal(size=n)
        tr["ee_fz"] = -(poured + 0.05 * np.sin(3 * pos)) + 3 * noise * rng.normal(size=n)
        tr["ee_tx"] = 0.05 * pos * held + noise * rng.normal(size=n)
        tr["ee_ty"] = -0.04 * poured + noise * rng.normal(size=n)
        tr["ee_tz"] = noise * rng.normal(size=n)
        basis = np.stack([held - 3.0, np.sin(pos), np.ones(n)], axis=1)
        bt = 30.0 * basis @ mix.T + 5.0 * rng.normal(size=(n, 38))
        for j, name in enumerate(schema.BIOTAC):
            tr[name] = bt[:, j]
        tr[schema.GROUND_TRUTH] = poured
        tr[schema.TRUE_POURED] = poured
        out.append(tr)
    return out

