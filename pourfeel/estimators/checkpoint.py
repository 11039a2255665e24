"""Saving and loading estimators: safetensors weights plus a JSON config, never pickle.

One estimator is a folder::

    <dir>/model.safetensors   float32 tensors named as PouredWeightNet's state dict
    <dir>/config.json         format version, kind, feature names, normalisation, target scaling,
                              architecture, parameter count, the weights' SHA-256, training record
                              (config, seed, split trial ids, dataset fingerprint, best epoch,
                              validation loss, ...)

A models folder holds one such folder per kind: ``<models>/<kind>/``. :func:`load_models` reads
the kinds asked for at once; :class:`ModelsFolder` reads each kind only when it is first used,
so a broken checkpoint of one kind does not stop work that does not need it.

Files are written with the usual permissions (``0666`` less the umask: ``0644`` under umask 022),
to a temporary file in the same folder that is flushed to disk and then renamed, so a crash never
leaves half a file; the weights are written first and the config, which records the weights'
SHA-256, last, so a config never describes weights that were not written with it.

Loading parses JSON and safetensors only (no ``torch.load``, no pickle, no code execution) and
checks every field of the config and every tensor against the architecture before building the
:class:`Estimator`. Whatever is wrong (a missing file, a folder where a file belongs, bytes that
are not UTF-8 or not JSON, a missing key, a null or a wrong type anywhere, a value out of range,
tensors truncated, missing, extra, of the wrong shape or dtype, or non-finite) is one
:class:`CheckpointError` line naming the file, the field and what would be valid.
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import math
import os
import secrets
import stat
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import safetensors
import safetensors.numpy

from pourfeel.config import json_safe
from pourfeel.errors import CheckpointError, PourfeelError
from pourfeel.estimators.features import KINDS, Normalizer, feature_names
from pourfeel.estimators.networks import ArchSpec, Estimator

FORMAT = "pourfeel-estimator"
FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
CONFIG_MAX_BYTES = 16 << 20
"""Largest config.json read [bytes] (a real one is a few kB)."""
WEIGHTS_MAX_BYTES = 256 << 20
"""Largest model.safetensors read [bytes] (the largest valid network is ~10 MB)."""

_TACTILE_KINDS = ("tactile", "multimodal")
EXTRA_KINDS = ("hybrid",)
"""Estimators beyond the paper's three that a models folder may hold (:mod:`pourfeel.estimators.hybrid`)."""
FOLDER_KINDS = (*KINDS, *EXTRA_KINDS)

# ----------------------------------------------------------------------------------- writing


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename.

    The temporary file is created with mode 0666, so the umask gives the final file its usual
    permissions; it is flushed to disk before the rename.
    """
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(path.parent)


def estimator_config(est: Estimator, weights_sha256: str | None = None) -> dict[str, Any]:
    """The JSON document stored beside the weights (``weights_sha256``: of model.safetensors)."""
    cfg: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": est.kind,
        "features": list(est.features),
        "normalization": est.normalizer.to_json(),
        "target_scaling": {"mean": est.target_mean, "std": est.target_std},
        "architecture": est.arch.to_json(),
        "param_count": est.arch.param_count(),
    }
    if weights_sha256 is not None:
        cfg["weights_sha256"] = weights_sha256
    cfg["training"] = dict(est.info)
    return json_safe(cfg)


def _rescue(kind: str, weights: bytes, config: bytes) -> Path | None:
    """Save a checkpoint whose own place failed to a new folder in the system's temporary folder."""
    try:
        d = Path(tempfile.mkdtemp(prefix=f"pourfeel-{kind}-"))
        _write_atomic(d / WEIGHTS_FILE, weights)
        _write_atomic(d / CONFIG_FILE, config)
    except OSError:
        return None
    return d


def save_estimator(est: Estimator, directory: str | Path, *, rescue: bool = True) -> Path:
    """Write ``est`` to ``directory`` (created if needed); returns the folder.

    With ``rescue``, a checkpoint that cannot be written to ``directory`` (a full disk, a
    read-only folder) is saved to a new folder in the system's temporary folder instead, and the
    error names it, so a finished training is never thrown away.

    Raises:
        CheckpointError: the folder or a file in it cannot be written (the message says which,
            why, and where the checkpoint was saved instead).
    """
    d = Path(directory)
    tensors = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in est.weights.items()}
    meta = {"format": FORMAT, "format_version": str(FORMAT_VERSION), "kind": est.kind}
    weights = safetensors.numpy.save(tensors, metadata=meta)
    sha = hashlib.sha256(weights).hexdigest()
    text = json.dumps(estimator_config(est, sha), indent=2, allow_nan=False) + "\n"
    target = d
    try:
        d.mkdir(parents=True, exist_ok=True)
        target = d / WEIGHTS_FILE
        _write_atomic(target, weights)
        target = d / CONFIG_FILE
        _write_atomic(target, text.encode("utf-8"))
    except OSError as exc:
        saved = _rescue(est.kind, weights, text.encode("utf-8")) if rescue else None
        keep = (f"; the trained estimator was saved to {saved} instead (move that folder into place)" if saved
                else "; it could not be saved anywhere else either" if rescue else "")
        raise CheckpointError(f"cannot write the {est.kind} checkpoint: {target}: "
                              f"{exc.strerror or exc}{keep}") from None
    return d


def check_writable(directory: str | Path, kinds: Sequence[str] = KINDS) -> Path:
    """Refuse, before any training, a models folder the checkpoints of ``kinds`` cannot be saved in.

    Nothing is created: an existing folder is probed with a temporary file (removed again), a
    missing one needs its nearest existing parent to be a writable folder.

    Raises:
        CheckpointError: the path or a ``<kind>`` sub-folder is a file, a checkpoint file's place
            is taken by a folder, or the folder cannot be written.
    """
    root = Path(directory)
    if root.exists() and not root.is_dir():
        raise CheckpointError(f"models folder {root} is a file; valid: a folder (created if missing)")
    for kind in kinds:
        sub = root / kind
        if sub.exists() and not sub.is_dir():
            raise CheckpointError(f"{sub} is a file; the {kind} checkpoint needs a folder there (remove it)")
        for name in (WEIGHTS_FILE, CONFIG_FILE):
            p = sub / name
            if p.exists() and not p.is_file():
                raise CheckpointError(f"{p} is not a regular file, so the {kind} checkpoint cannot be "
                                      "saved there (remove it)")
    if root.is_dir():
        probe = root / f".pourfeel-write-test.{secrets.token_hex(6)}"
        try:
            os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
            os.unlink(probe)
        except OSError as exc:
            raise CheckpointError(f"cannot write to the models folder {root}: {exc.strerror or exc}") from None
        return root
    parent = root.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise CheckpointError(f"cannot create the models folder {root}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CheckpointError(f"cannot create the models folder {root}: {parent} is not writable")
    return root


def save_models(estimators: Mapping[str, Estimator] | Sequence[Estimator], directory: str | Path) -> Path:
    """Write each estimator to ``directory/<kind>/``; returns ``directory``."""
    ests = list(estimators.values()) if isinstance(estimators, Mapping) else list(estimators)
    root = Path(directory)
    for est in ests:
        save_estimator(est, root / est.kind)
    return root


# ----------------------------------------------------------------------------------- reading


def _read_file(path: Path, limit: int) -> bytes:
    """The bytes of the regular file ``path`` (at most ``limit``), read without blocking on a FIFO."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    holds = f"a checkpoint folder holds {CONFIG_FILE} and {WEIGHTS_FILE}"
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint file missing: {path} ({holds})") from None
    except OSError as exc:
        if exc.errno == errno.ENOTDIR:
            raise CheckpointError(f"checkpoint folder {path.parent} is not a folder ({holds})") from None
        raise CheckpointError(f"{path} cannot be read: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise CheckpointError(f"{path} is a folder; valid: a file ({holds})")
        if not stat.S_ISREG(st.st_mode):
            raise CheckpointError(f"{path} is not a regular file; valid: a file ({holds})")
        if st.st_size > limit:
            raise CheckpointError(f"{path} is {st.st_size} bytes; a valid one is at most {limit} bytes")
        os.set_blocking(fd, True)
        chunks, total = [], 0
        while True:
            b = os.read(fd, min(1 << 20, limit + 1 - total))
            if not b:
                break
            chunks.append(b)
            total += len(b)
            if total > limit:
                raise CheckpointError(f"{path} is over {limit} bytes; a valid one is at most {limit} bytes")
        return b"".join(chunks)
    except OSError as exc:
        raise CheckpointError(f"{path} cannot be read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


def _describe(v: Any) -> str:
    """A short, one-line account of a JSON value (never a recursive repr)."""
    if v is _MISSING:
        return "missing"
    if v is None:
        return "null"
    if isinstance(v, bool):
        return f"a boolean ({'true' if v else 'false'})"
    if isinstance(v, int):
        s = str(v) if abs(v) < 10**30 else f"{str(v)[:12]}... ({len(str(v))} digits)"
        return f"an integer ({s})"
    if isinstance(v, float):
        return f"a number ({v!r})"
    if isinstance(v, str):
        return f"a string ({v[:40]!r}{'...' if len(v) > 40 else ''})"
    if isinstance(v, list):
        return f"a list of {len(v)} item{'s' if len(v) != 1 else ''}"
    if isinstance(v, dict):
        keys = list(v)[:6]
        return f"an object with keys {keys}{'...' if len(v) > 6 else ''}"
    return type(v).__name__


class _Fields:
    """Typed access to a parsed config; every failure names the file, the field and what is valid."""

    def __init__(self, path: Path):
        self.path = path

    def fail(self, field: str, problem: str, valid: str) -> NoReturn:
        raise CheckpointError(f"{self.path}: '{field}' {problem}; valid: {valid}")

    def wrong(self, field: str, value: Any, valid: str) -> NoReturn:
        self.fail(field, "is missing" if value is _MISSING else f"is {_describe(value)}", valid)

    def obj(self, value: Any, field: str, required: Sequence[str], optional: Sequence[str] = (),
            closed: bool = True) -> dict[str, Any]:
        keys = [*required, *optional]
        valid = f"an object with keys {list(keys)}" + ("" if closed else " (and others)")
        if not isinstance(value, dict):
            self.wrong(field, value, valid)
        missing = [k for k in required if k not in value]
        if missing:
            self.fail(f"{field}.{missing[0]}" if field else missing[0], "is missing", valid)
        if closed:
            unknown = [k for k in value if k not in keys]
            if unknown:
                self.fail(field or "(top level)", f"has unknown key {unknown[0][:40]!r}", valid)
        return value

    def integer(self, value: Any, field: str, lo: int | None = None, hi: int | None = None) -> int:
        valid = "an integer" + _range(lo, hi)
        if isinstance(value, bool) or not isinstance(value, int):
            self.wrong(field, value, valid)
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            self.fail(field, f"is {_describe(value)}, out of range", valid)
        return value

    def number(self, value: Any, field: str, lo: float | None = None, hi: float | None = None,
               positive: bool = False, nullable: bool = False) -> float | None:
        valid = ("a positive finite number" if positive else "a finite number") + _range(lo, hi)
        if nullable:
            valid += " or null"
        if value is None and nullable:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.wrong(field, value, valid)
        try:
            x = float(value)
        except OverflowError:
            self.fail(field, f"is {_describe(value)}, too large", valid)
        if not math.isfinite(x) or (positive and x <= 0) or (lo is not None and x < lo) or (hi is not None and x > hi):
            self.fail(field, f"is {_describe(value)}, out of range", valid)
        return x

    def string(self, value: Any, field: str, choices: Sequence[str] | None = None,
               nullable: bool = False) -> str | None:
        valid = f"one of {list(choices)}" if choices is not None else "a string"
        if nullable:
            valid += " or null"
        if value is None and nullable:
            return None
        if not isinstance(value, str):
            self.wrong(field, value, valid)
        if choices is not None and value not in choices:
            self.fail(field, f"is {_describe(value)}", valid)
        return value

    def boolean(self, value: Any, field: str) -> bool:
        if not isinstance(value, bool):
            self.wrong(field, value, "true or false")
        return value

    def numbers(self, value: Any, field: str, length: int, positive: bool = False) -> list[float]:
        valid = f"a list of {length} {'positive ' if positive else ''}finite numbers"
        if not isinstance(value, list):
            self.wrong(field, value, valid)
        if len(value) != length:
            self.fail(field, f"has {len(value)} items", valid)
        return [self.number(v, f"{field}[{i}]", positive=positive) for i, v in enumerate(value)]

    def trial_ids(self, value: Any, field: str) -> list[int | str]:
        valid = "a list of trial ids (integers or strings)"
        if not isinstance(value, list):
            self.wrong(field, value, valid)
        for i, v in enumerate(value):
            if isinstance(v, bool) or not isinstance(v, (int, str)):
                self.wrong(f"{field}[{i}]", v, "a trial id (an integer or a string)")
        return value

    def params(self, value: Any, field: str, cls: type, required: bool) -> Any:
        """A :class:`pourfeel.config.Params` dataclass from a JSON object, every field typed and in range."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        obj = self.obj(value, field, list(fields) if required else [], [] if required else list(fields))
        kw: dict[str, Any] = {}
        for name, v in obj.items():
            f = fields[name]
            default, meta, where = f.default, f.metadata, f"{field}.{name}"
            if meta.get("choices") is not None:
                kw[name] = self.string(v, where, [str(c) for c in meta["choices"]])
            elif isinstance(default, bool):
                kw[name] = self.boolean(v, where)
            elif isinstance(default, int):
                kw[name] = self.integer(v, where, meta.get("lo"), meta.get("hi"))
            elif isinstance(default, float):
                kw[name] = self.number(v, where, meta.get("lo"), meta.get("hi"))
            else:
                kw[name] = self.string(v, where)
        try:
            return cls(**kw)
        except PourfeelError as exc:  # cross-field checks
            self.fail(field, f"is inconsistent ({exc})", f"a valid {cls.__name__}")


class _Missing:
    def __repr__(self) -> str:
        return "missing"


_MISSING: Any = _Missing()


def _range(lo: float | None, hi: float | None) -> str:
    if lo is None and hi is None:
        return ""
    if hi is None:
        return f" >= {lo}"
    if lo is None:
        return f" <= {hi}"
    return f" in [{lo}, {hi}]"


def _no_constant(name: str) -> NoReturn:
    raise ValueError(f"{name} is not a JSON number")


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"duplicate key {k[:40]!r}")
        out[k] = v
    return out


def _parse_config(path: Path) -> dict[str, Any]:
    raw = _read_file(path, CONFIG_MAX_BYTES)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CheckpointError(f"{path} is not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}); "
                              "valid: a UTF-8 JSON object") from None
    try:
        cfg = json.loads(text, parse_constant=_no_constant, object_pairs_hook=_no_duplicates)
    except RecursionError:
        raise CheckpointError(f"{path} is not valid JSON: nested too deeply") from None
    except ValueError as exc:  # JSONDecodeError, NaN/Infinity, duplicate keys, a huge integer
        raise CheckpointError(f"{path} is not valid JSON: {str(exc).splitlines()[0][:200]}") from None
    if not isinstance(cfg, dict):
        raise CheckpointError(f"{path}: the config is {_describe(cfg)}; valid: a JSON object")
    return cfg


_TOP_REQUIRED = ("format", "format_version", "kind", "features", "normalization", "architecture")
_TOP_OPTIONAL = ("target_scaling", "param_count", "weights_sha256", "training")


def _check_training(f: _Fields, info: Any) -> dict[str, Any]:
    """The training record: an open object whose known keys are typed (readers rely on them)."""
    from pourfeel.estimators.training import TrainConfig

    info = f.obj(info, "training", [], closed=False)
    for key, v in info.items():
        where = f"training.{key}"
        if key == "seed":
            f.integer(v, where)
        elif key == "train_config":
            f.params(v, where, TrainConfig, required=False)
        elif key == "split":
            f.obj(v, where, ["train", "val", "test"])
            for part in ("train", "val", "test"):
                f.trial_ids(v[part], f"{where}.{part}")
        elif key == "rows":
            f.obj(v, where, ["train", "val", "test"])
            for part in ("train", "val", "test"):
                f.integer(v[part], f"{where}.{part}", 0)
        elif key in ("best_epoch", "dropped_rows"):
            f.integer(v, where, 0)
        elif key in ("val_loss_n2", "final_train_loss_n2", "train_seconds"):
            f.number(v, where, lo=0.0, nullable=True)
        elif key == "dataset_fingerprint":
            f.string(v, where, nullable=True)
        elif key in ("engine", "torch_version", "arm"):  # arm: whose data trained it (pour checks it)
            f.string(v, where)
    return info


def _read_weights(path: Path, kind: str, shapes: Mapping[str, tuple[int, ...]],
                  sha256: str | None, cfg_path: Path) -> dict[str, np.ndarray]:
    raw = _read_file(path, WEIGHTS_MAX_BYTES)
    try:
        entries = safetensors.deserialize(raw)
    except (safetensors.SafetensorError, ValueError, TypeError, KeyError, OverflowError) as exc:
        first = (str(exc).splitlines() or [type(exc).__name__])[0][:200]
        raise CheckpointError(f"{path} is not a readable safetensors file: {first}") from None
    header = {name: info for name, info in entries}
    missing = sorted(set(shapes) - set(header))
    extra = sorted(n[:40] for n in set(header) - set(shapes))
    if missing or extra:
        raise CheckpointError(f"{path}: tensors do not fit a {kind} network: missing {missing}, unexpected "
                              f"{extra[:6]}; valid: exactly {list(shapes)}")
    out: dict[str, np.ndarray] = {}
    for name, shape in shapes.items():
        info = header[name]
        got = tuple(int(s) for s in info["shape"])
        if got != shape:
            raise CheckpointError(f"{path}: tensor {name!r} has shape {got}, the architecture needs {shape}")
        if info["dtype"] != "F32":
            raise CheckpointError(f"{path}: tensor {name!r} is {info['dtype']}, expected float32 (F32)")
        data = info["data"]
        if len(data) != 4 * math.prod(shape):  # safetensors checks this; never trust it blindly
            raise CheckpointError(f"{path}: tensor {name!r} holds {len(data)} bytes, {shape} float32 need "
                                  f"{4 * math.prod(shape)}")
        t = np.frombuffer(bytes(data), dtype="<f4").reshape(shape).astype(np.float32)
        if not np.isfinite(t).all():
            raise CheckpointError(f"{path}: tensor {name!r} has non-finite values; valid: finite float32")
        out[name] = t
    # last, so that a damaged file gets the specific message above
    if sha256 is not None and hashlib.sha256(raw).hexdigest() != sha256:
        raise CheckpointError(f"{path} is not the weights {cfg_path} was written with (its SHA-256 differs "
                              "from 'weights_sha256'); valid: the pair saved together (retrain or restore both)")
    return out


def open_checkpoint(directory: str | Path) -> tuple[Path, Path, dict[str, Any], _Fields]:
    """The checks every estimator folder passes first: a folder with both files, a config that is
    a pourfeel estimator of a readable format version. Returns ``(config path, weights path,
    config, field checker)``; the caller checks its own fields."""
    d = Path(directory)
    if d.exists() and not d.is_dir():
        raise CheckpointError(f"{d} is a file; valid: a checkpoint folder holding {CONFIG_FILE} and {WEIGHTS_FILE}")
    cfg_path, w_path = d / CONFIG_FILE, d / WEIGHTS_FILE
    cfg = _parse_config(cfg_path)
    if not w_path.exists():  # both files are needed; say so before the config's details
        _read_file(w_path, WEIGHTS_MAX_BYTES)
    f = _Fields(cfg_path)
    if cfg.get("format") != FORMAT:
        raise CheckpointError(f"{cfg_path}: not a pourfeel estimator (format {_describe(cfg.get('format', _MISSING))}, "
                              f"expected {FORMAT!r})")
    version = cfg.get("format_version", _MISSING)
    if isinstance(version, bool) or not isinstance(version, int) or not 1 <= version <= FORMAT_VERSION:
        raise CheckpointError(f"{cfg_path}: format version {_describe(version)} is not supported (this pourfeel "
                              f"reads 1..{FORMAT_VERSION})")
    return cfg_path, w_path, cfg, f


def load_estimator(directory: str | Path, expect_features: Sequence[str] | None = None) -> Estimator:
    """Read an estimator written by :func:`save_estimator`.

    Args:
        directory: the estimator's folder.
        expect_features: the feature names the caller will feed, in order; if given, the
            checkpoint's must be identical.

    Raises:
        CheckpointError: (one line naming the file, the field and what is valid) missing files or
            a folder in their place; a config that is not UTF-8 JSON, is of a foreign or newer
            format, lacks a key, or has a null, a wrong type or an out-of-range value in any field
            (nested ones included); features that differ from ``expect_features`` or do not fit
            the architecture; weights that are not safetensors, were not written with this
            config, or hold tensors missing, extra, of the wrong shape or dtype, or non-finite.
    """
    d = Path(directory)
    cfg_path, w_path, cfg, f = open_checkpoint(d)
    f.obj(cfg, "", _TOP_REQUIRED, _TOP_OPTIONAL)
    kind = f.string(cfg["kind"], "kind", KINDS)
    arch = f.params(cfg["architecture"], "architecture", ArchSpec, required=True)
    if arch.kind != kind:
        f.fail("architecture.kind", f"is {arch.kind!r} but 'kind' is {kind!r}", f"{kind!r}")
    if arch.tactile != (kind in _TACTILE_KINDS):
        f.fail("architecture.tactile", f"is {arch.tactile} for a {kind} network", str(kind in _TACTILE_KINDS).lower())
    features = cfg["features"]
    if not isinstance(features, list):
        f.wrong("features", features, f"a list of {arch.input_dim} column names")
    for i, name in enumerate(features):
        if not isinstance(name, str) or not name:
            f.wrong(f"features[{i}]", name, "a column name (a non-empty string)")
    if len(features) != arch.input_dim:
        raise CheckpointError(f"{cfg_path}: 'features' has {len(features)} features but the architecture reads "
                              f"{arch.input_dim}; valid: a list of {arch.input_dim} column names")
    if len(set(features)) != len(features):
        dup = next(n for n in features if features.count(n) > 1)
        f.fail("features", f"names {dup[:40]!r} twice", "distinct column names")
    if expect_features is not None and list(expect_features) != features:
        extra = [n for n in features if n not in expect_features]
        missing = [n for n in expect_features if n not in features]
        detail = f"missing {missing[:6]}, unexpected {extra[:6]}" if extra or missing else "same names, different order"
        raise CheckpointError(
            f"{d}: the {kind} checkpoint reads features {_abbrev(features)}, but {_abbrev(list(expect_features))} "
            f"were expected ({detail})"
        )
    norm_cfg = f.obj(cfg["normalization"], "normalization", ["mean", "std"])
    mean = f.numbers(norm_cfg["mean"], "normalization.mean", arch.input_dim)
    std = f.numbers(norm_cfg["std"], "normalization.std", arch.input_dim, positive=True)
    t_mean, t_std = 0.0, 1.0
    if "target_scaling" in cfg:
        ts = f.obj(cfg["target_scaling"], "target_scaling", ["mean", "std"])
        t_mean = f.number(ts["mean"], "target_scaling.mean")
        t_std = f.number(ts["std"], "target_scaling.std", positive=True)
    if "param_count" in cfg:
        n = arch.param_count()
        if f.integer(cfg["param_count"], "param_count", 0) != n:
            f.fail("param_count", f"is {cfg['param_count']} but the architecture has {n} parameters", str(n))
    sha = None
    if "weights_sha256" in cfg:
        sha = f.string(cfg["weights_sha256"], "weights_sha256")
        if len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
            f.fail("weights_sha256", f"is {_describe(sha)}", "64 lowercase hex digits")
    info = _check_training(f, cfg["training"]) if "training" in cfg else {}
    tensors = _read_weights(w_path, kind, arch.param_shapes(), sha, cfg_path)
    try:
        return Estimator(arch, features, Normalizer(np.asarray(mean), np.asarray(std)), tensors, t_mean, t_std, info)
    except PourfeelError as exc:
        raise CheckpointError(f"{d}: {exc}") from None


def _abbrev(names: Sequence[str]) -> str:
    return str(list(names)) if len(names) <= 8 else f"{list(names[:4])[:-1]} ... ({len(names)} names)"


class ModelsFolder(Mapping[str, Estimator]):
    """The estimators of a models folder, keyed by kind, each read when first asked for.

    ``kind in folder`` says whether ``<folder>/<kind>`` exists; ``folder[kind]`` reads that
    checkpoint (once) and raises its :class:`CheckpointError` if it is broken, so a corrupt
    ``tactile/`` stops only what needs the tactile estimator.

    Raises:
        CheckpointError: on construction, when the folder is missing, is a file, or holds no
            ``<kind>`` sub-folder.
    """

    def __init__(self, directory: str | Path):
        self.root = Path(directory)
        if not self.root.exists():
            raise CheckpointError(f"models folder not found: {self.root}")
        if not self.root.is_dir():
            raise CheckpointError(f"models folder {self.root} is a file; valid: a folder with sub-folders {list(FOLDER_KINDS)}")
        self._kinds = [k for k in FOLDER_KINDS if os.path.lexists(self.root / k)]
        if not self._kinds:
            raise CheckpointError(f"{self.root} holds no estimator; expected sub-folders named {list(FOLDER_KINDS)}")
        self._loaded: dict[str, Estimator] = {}

    def __getitem__(self, kind: str) -> Estimator:
        if kind not in self._kinds:
            raise KeyError(kind)
        if kind not in self._loaded:
            sub = self.root / kind
            if kind == "hybrid":
                from pourfeel.estimators.hybrid import load_hybrid

                self._loaded[kind] = load_hybrid(sub)
                return self._loaded[kind]
            est = load_estimator(sub, expect_features=feature_names(kind))
            if est.kind != kind:
                raise CheckpointError(f"{sub} holds a {est.kind} checkpoint, not {kind}")
            self._loaded[kind] = est
        return self._loaded[kind]

    def __contains__(self, kind: object) -> bool:
        return kind in self._kinds

    def __iter__(self) -> Iterator[str]:
        return iter(self._kinds)

    def __len__(self) -> int:
        return len(self._kinds)

    def __repr__(self) -> str:
        return f"ModelsFolder({str(self.root)!r}, kinds={self._kinds}, loaded={sorted(self._loaded)})"


def load_models(directory: str | Path, kinds: Sequence[str] | None = None) -> dict[str, Estimator]:
    """The estimators ``kinds`` of a models folder (default: every kind present), read now.

    Each ``directory/<kind>/`` must hold a checkpoint of that kind whose features are the
    schema's list for it (:func:`pourfeel.estimators.features.feature_names`). To read only what
    is used, see :class:`ModelsFolder`.

    Raises:
        CheckpointError: no folder, a requested kind unknown or missing, or any checkpoint read
            that fails :func:`load_estimator`.
    """
    folder = ModelsFolder(directory)
    wanted = list(kinds) if kinds is not None else list(folder)
    out: dict[str, Estimator] = {}
    for kind in wanted:
        if kind not in FOLDER_KINDS:
            raise CheckpointError(f"unknown kind {kind!r}; valid kinds are {list(FOLDER_KINDS)}")
        if kind not in folder:
            raise CheckpointError(f"{folder.root} has no {kind} estimator (expected {folder.root / kind}/)")
        out[kind] = folder[kind]
    return out
