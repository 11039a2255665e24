"""Evaluation protocols: TOML files with one ``[[trial]]`` table per closed-loop pour.

Fields of a trial:

- ``name`` (string, unique), ``speed_mlps`` (pour rate [ml/s]), ``source_ml``, ``target_ml``;
- where to pour: ``location`` (a named location of the cell) **or** ``receiver_xy_m = [x, y]``
  (any reachable spot on the table, base frame [m]; the pour pose comes from inverse kinematics);
- how to hold the cup: ``grasp`` (a named grasp) **or** ``grasp_height_mm`` / ``grasp_offset_mm``
  (offsets from the trained grasp [mm]).

Everything that does not depend on the world is checked when the file is loaded, before any
pour runs: a wrong type, range or kind of table, an unknown field, options that contradict each
other, a target above the source, repeated names. Each problem is one :class:`ConfigError` line
that starts with the file and names the TOML path (``trial[3].speed_mlps``, counting from 0).

The paper's Table II and its novel locations and grasps ship as built-in protocols.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from pourfeel.config import file_label, load_toml, show, toml_key
from pourfeel.control.controller import MIN_TARGET_ML
from pourfeel.errors import ConfigError, ConfigFileError

BUILTIN = ("table2", "novel-locations", "novel-grasps")
"""The paper's protocols (its Tables I and III)."""

EXTRA = ("user",)
"""Built-in protocols beyond the paper's: ``user``, pours a user would ask for (the "Beyond the
paper" section of ``pourfeel reproduce``)."""

SPEED_RANGE_MLPS = (1.0, 200.0)
"""Pour rates a trial may ask for [ml/s] (the paper's are 15-80)."""
MAX_VOLUME_ML = 2000.0
"""Largest source or target volume a trial may give [ml] (the cell's cups hold far less)."""
XY_RANGE_M = 1.5
"""``receiver_xy_m`` components lie in [-XY_RANGE_M, XY_RANGE_M] [m] (base frame)."""
GRASP_HEIGHT_RANGE_MM = 40.0
GRASP_OFFSET_RANGE_MM = 5.0
MAX_NAME_CHARS = 80
"""Longest trial name (it appears in tables, figures and the report)."""

FIELDS: dict[str, str] = {
    "name": f"a unique name, at most {MAX_NAME_CHARS} printable characters",
    "speed_mlps": "pour rate [ml/s]",
    "source_ml": "water in the source container [ml]",
    "target_ml": "volume to pour [ml]",
    "location": "a named location of the cell",
    "receiver_xy_m": "[x, y] of the receiver in the base frame [m]",
    "grasp": "a named grasp",
    "grasp_height_mm": "grasp height offset from the trained grasp [mm]",
    "grasp_offset_mm": "grasp offset along the fingers from the trained grasp [mm]",
}
"""Every field a ``[[trial]]`` table may hold, with what it takes."""
REQUIRED = ("speed_mlps", "source_ml", "target_ml")


@dataclass(frozen=True)
class ProtocolTrial:
    """One closed-loop pour of a protocol (units as in the file: ml, ml/s, m, mm).

    Validated on construction (a :class:`ConfigError` names the trial and the field).
    """

    name: str
    speed_mlps: float
    source_ml: float
    target_ml: float
    location: str | None = "trained"
    receiver_xy_m: tuple[float, float] | None = None
    grasp: str | None = "trained"
    grasp_height_mm: float = 0.0
    grasp_offset_mm: float = 0.0

    def __post_init__(self) -> None:
        where = f"trial {self.name!r}"
        _check_name(f"{where}: name", self.name)
        _number(f"{where}: speed_mlps", self.speed_mlps, *SPEED_RANGE_MLPS, "ml/s")
        _number(f"{where}: source_ml", self.source_ml, 0.0, MAX_VOLUME_ML, "ml", open_lo=True)
        _number(f"{where}: target_ml", self.target_ml, MIN_TARGET_ML, MAX_VOLUME_ML, "ml")
        _target_fits(where + ": ", self.target_ml, self.source_ml)
        if self.receiver_xy_m is not None:
            if self.location is not None:
                raise ConfigError(f"{where}: give either location or receiver_xy_m, not both")
            if not isinstance(self.receiver_xy_m, tuple) or len(self.receiver_xy_m) != 2:
                raise ConfigError(f"{where}: receiver_xy_m must be (x, y) [m], got {self.receiver_xy_m!r}")
            for k, v in enumerate(self.receiver_xy_m):
                _number(f"{where}: receiver_xy_m[{k}]", v, -XY_RANGE_M, XY_RANGE_M, "m")
        elif self.location is not None and not isinstance(self.location, str):
            raise ConfigError(f"{where}: location must be a location name, got {self.location!r}")
        if self.grasp is not None:
            if not isinstance(self.grasp, str):
                raise ConfigError(f"{where}: grasp must be a grasp name, got {self.grasp!r}")
            if self.grasp_height_mm != 0.0 or self.grasp_offset_mm != 0.0:
                raise ConfigError(f"{where}: give either grasp or grasp_height_mm/grasp_offset_mm, not both")
        _number(f"{where}: grasp_height_mm", self.grasp_height_mm, -GRASP_HEIGHT_RANGE_MM,
                GRASP_HEIGHT_RANGE_MM, "mm")
        _number(f"{where}: grasp_offset_mm", self.grasp_offset_mm, -GRASP_OFFSET_RANGE_MM,
                GRASP_OFFSET_RANGE_MM, "mm")


@dataclass(frozen=True)
class Protocol:
    """A named list of trials (names unique)."""

    name: str
    trials: tuple[ProtocolTrial, ...]

    def __post_init__(self) -> None:
        seen: dict[str, int] = {}
        for i, t in enumerate(self.trials):
            if t.name in seen:
                raise ConfigError(f"protocol {self.name}: trial[{i}] repeats the name {t.name!r} of "
                                  f"trial[{seen[t.name]}]; trial names must be unique")
            seen[t.name] = i


def _number(where: str, value: Any, lo: float, hi: float, unit: str, *, open_lo: bool = False) -> float:
    """``value`` as a float in [lo, hi] (``(lo, hi]`` with ``open_lo``), or a ConfigError."""
    rng = f"{'(' if open_lo else '['}{lo:g}, {hi:g}] {unit}"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where} must be a number in {rng}, got {show(value)}")
    try:
        v = float(value)
    except OverflowError:
        raise ConfigError(f"{where} = {show(value)} is out of range; valid range is {rng}") from None
    if not math.isfinite(v):
        raise ConfigError(f"{where} is {show(v)}; give a finite number in {rng}")
    if v < lo or v > hi or (open_lo and v == lo):
        raise ConfigError(f"{where} = {show(value)} is out of range; valid range is {rng}")
    return v


def _check_name(where: str, name: Any) -> str:
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(f"{where} must be a non-empty string, got {show(name)}")
    if len(name) > MAX_NAME_CHARS or not name.isprintable():
        raise ConfigError(f"{where} = {show(name)} is not valid; a trial name is at most "
                          f"{MAX_NAME_CHARS} printable characters (no tabs or line breaks)")
    return name


def _target_fits(where: str, target: float, source: float) -> None:
    if target > source:
        raise ConfigError(f"{where}target_ml = {target:g} is more than source_ml = {source:g}; "
                          f"the target must be at most the source")


def _choice(where: str, value: Any, valid: tuple[str, ...] | None, what: str, alternative: str) -> str:
    if not isinstance(value, str):
        raise ConfigError(f"{where} must be a {what} name (a string), got {show(value)}"
                          + (f"; valid {what}s are {list(valid)}" if valid else ""))
    if valid is not None and value not in valid:
        near = difflib.get_close_matches(value, valid, n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise ConfigError(f"{where} = {show(value)} is not a known {what}{hint}; valid {what}s are "
                          f"{list(valid)} (or give {alternative})")
    return value


def parse_trial(raw: Any, index: int, locations: tuple[str, ...] | None = None,
                grasps: tuple[str, ...] | None = None, label: str = "") -> ProtocolTrial:
    """Validate one ``[[trial]]`` table (``trial[index]``); errors name it and the field.

    Args:
        raw: the table as TOML gives it.
        index: its place in the file, from 0.
        locations, grasps: the valid names (None: the simulated cell's).
        label: what every message starts with (the file).
    """
    if locations is None or grasps is None:
        from pourfeel.sim.scene import GRASP_NAMES, LOCATION_NAMES

        locations = LOCATION_NAMES if locations is None else locations
        grasps = GRASP_NAMES if grasps is None else grasps
    pre = f"{label}: " if label else ""
    at = f"trial[{index}]"
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{pre}{at} must be a [[trial]] table, got {show(raw)}")
    name = raw.get("name", f"#{index + 1}")
    _check_name(f"{pre}{at}.name", name)
    tail = f" (trial {name!r})"

    def fail(msg: str) -> ConfigError:
        return ConfigError(f"{pre}{msg}{tail}")

    unknown = [k for k in raw if k not in FIELDS]
    if unknown:
        near = difflib.get_close_matches(str(unknown[0]), list(FIELDS), n=1)
        hint = f" (did you mean '{near[0]}'?)" if near else ""
        raise fail(f"unknown field '{at}.{toml_key(unknown[0])}'{hint}; valid fields of a [[trial]] are "
                   + ", ".join(FIELDS))
    for key in REQUIRED:
        if key not in raw:
            raise fail(f"{at} has no {key} ({FIELDS[key]}); every [[trial]] needs "
                       + ", ".join(REQUIRED))
    try:
        speed = _number(f"{at}.speed_mlps", raw["speed_mlps"], *SPEED_RANGE_MLPS, "ml/s")
        source = _number(f"{at}.source_ml", raw["source_ml"], 0.0, MAX_VOLUME_ML, "ml", open_lo=True)
        target = _number(f"{at}.target_ml", raw["target_ml"], MIN_TARGET_ML, MAX_VOLUME_ML, "ml")
        _target_fits(f"{at}.", target, source)
    except ConfigError as exc:
        raise fail(str(exc)) from None

    if "location" in raw and "receiver_xy_m" in raw:
        raise fail(f"{at} gives both location and receiver_xy_m; give one: a named location "
                   f"{list(locations)} or receiver_xy_m = [x, y]")
    location: str | None = "trained"
    xy: tuple[float, float] | None = None
    if "receiver_xy_m" in raw:
        v = raw["receiver_xy_m"]
        if not isinstance(v, list) or len(v) != 2:
            raise fail(f"{at}.receiver_xy_m must be [x, y] (two numbers [m]), got {show(v)}")
        try:
            xy = (_number(f"{at}.receiver_xy_m[0]", v[0], -XY_RANGE_M, XY_RANGE_M, "m"),
                  _number(f"{at}.receiver_xy_m[1]", v[1], -XY_RANGE_M, XY_RANGE_M, "m"))
        except ConfigError as exc:
            raise fail(str(exc)) from None
        location = None
    elif "location" in raw:
        try:
            location = _choice(f"{at}.location", raw["location"], locations, "location",
                               "receiver_xy_m = [x, y]")
        except ConfigError as exc:
            raise fail(str(exc)) from None

    explicit = [k for k in ("grasp_height_mm", "grasp_offset_mm") if k in raw]
    if explicit and "grasp" in raw:
        raise fail(f"{at} gives both grasp and {' and '.join(explicit)}; give one: a named grasp "
                   f"{list(grasps)} or the offsets from the trained grasp")
    grasp: str | None = "trained"
    height = offset = 0.0
    try:
        if explicit:
            grasp = None
            height = _number(f"{at}.grasp_height_mm", raw.get("grasp_height_mm", 0.0),
                             -GRASP_HEIGHT_RANGE_MM, GRASP_HEIGHT_RANGE_MM, "mm")
            offset = _number(f"{at}.grasp_offset_mm", raw.get("grasp_offset_mm", 0.0),
                             -GRASP_OFFSET_RANGE_MM, GRASP_OFFSET_RANGE_MM, "mm")
        elif "grasp" in raw:
            grasp = _choice(f"{at}.grasp", raw["grasp"], grasps, "grasp",
                            "grasp_height_mm / grasp_offset_mm")
    except ConfigError as exc:
        raise fail(str(exc)) from None
    return ProtocolTrial(name, speed, source, target, location, xy, grasp, height, offset)


def load_protocol(name_or_path: str | Path, locations: tuple[str, ...] | None = None,
                  grasps: tuple[str, ...] | None = None) -> Protocol:
    """Load a built-in protocol by name (``table2``, ``novel-locations``, ``novel-grasps``) or a file.

    ``locations`` / ``grasps``: the valid names (None: the simulated cell's).

    Raises:
        ConfigError: one line that names the file and the TOML path of what is wrong
            (:class:`ConfigFileError` when the file cannot be read or is not TOML).
    """
    text_name = str(name_or_path)
    if text_name in BUILTIN + EXTRA:
        res = resources.files("pourfeel.protocols").joinpath(f"{text_name}.toml")
        with resources.as_file(res) as p:
            raw = load_toml(p)
        label, where = text_name, f"built-in protocol {text_name}"
    else:
        path = Path(name_or_path)
        try:
            absent = not path.exists() and not path.is_symlink()
        except (OSError, ValueError):  # a NUL in the path, a name too long: load_toml says which
            absent = False
        if absent:
            raise ConfigFileError(
                f"{file_label(text_name)}: no such file, and not a built-in protocol ({', '.join(BUILTIN + EXTRA)})"
            )
        raw = load_toml(path)
        label, where = path.stem, file_label(path)
    extra = [k for k in raw if k != "trial"]
    if extra:
        raise ConfigError(f"{where}: unknown top-level key '{toml_key(extra[0])}'; a protocol holds only "
                          "[[trial]] tables (one per pour)")
    tables = raw.get("trial")
    if tables is None or tables == []:
        raise ConfigError(f"{where}: no [[trial]] tables; write one [[trial]] table per pour with "
                          + ", ".join(REQUIRED))
    if isinstance(tables, Mapping):
        raise ConfigError(f"{where}: 'trial' is a single [trial] table; write each pour as "
                          "[[trial]] (double brackets: an array of tables)")
    if not isinstance(tables, list):
        raise ConfigError(f"{where}: 'trial' must be [[trial]] tables, one per pour, got {show(tables)}")
    trials = tuple(parse_trial(t, i, locations, grasps, where) for i, t in enumerate(tables))
    try:
        return Protocol(label, trials)
    except ConfigError as exc:
        raise ConfigError(str(exc).replace(f"protocol {label}: ", f"{where}: ", 1)) from None
