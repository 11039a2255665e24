"""One pour in the simulated cell, open loop or closed loop, with its result and traces.

This is the layer the CLI, the data campaign and the evaluation share: it wires a
:class:`~pourfeel.sim.world.SimCell` (through the :class:`~pourfeel.robot.base.Robot` protocol) to
the pour controller, a feedback source and, when data is being collected, the 100 Hz logger.

Accuracy is what the paper measured: the receiver's content weighed after the pour, once every
drop in flight has landed and the tail has drained, minus the target.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pourfeel.control.approach import HeldWeight
from pourfeel.control.controller import (
    ControllerParams,
    PourController,
    State,
    check_pour_request,
    run_pour,
)
from pourfeel.control.feedback import (
    AnalyticalFzFeedback,
    FeatureBuilder,
    FTFeedback,
    LearnedFeedback,
    WeightFeedback,
    plate_delay_s,
)
from pourfeel.control.outflow import CupModel
from pourfeel.data import schema
from pourfeel.data.groundtruth import fall_time
from pourfeel.data.logger import LipHeight, Phase, PourLogger, TickExtras
from pourfeel.errors import ConfigError
from pourfeel.kinematics import EndEffectorWrench
from pourfeel.robot.base import WRIST_JOINT
from pourfeel.sim.arms import arm_spec
from pourfeel.sim.world import SimCell, SimRobot, WorldConfig
from pourfeel.units import GRAVITY, WATER_DENSITY, ml_to_newton, newton_to_ml

FEEDBACKS = ("ft", "analytical-fz", "tactile", "proprioceptive", "multimodal", "hybrid")
LEARNED = ("tactile", "proprioceptive", "multimodal", "hybrid")
"""Sources that need a trained estimator (``hybrid`` is not one of the paper's: see
:mod:`pourfeel.estimators.hybrid`)."""
TACTILE_FEEDBACKS = ("tactile", "multimodal")
"""Sources that read the BioTacs: refused on an arm without them (the FR3)."""
ALL_POURED_ML = 1.0
"""A source with less than this left [ml] counts as "all contents poured out" (paper's *)."""


@dataclass
class PourResult:
    """The outcome of one pour (JSON keys of DESIGN.md) and, optionally, its traces."""

    target_ml: float | None
    poured_ml: float
    error_ml: float | None
    spilled_ml: float
    remaining_ml: float
    all_poured: bool
    onset_angle_deg: float | None
    duration_s: float
    sim_time_s: float
    wall_time_s: float
    outcome: str
    feedback: str
    detail: str = ""
    source_ml: float = 0.0
    seed: int = 0
    traces: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    table: Any = field(default=None, repr=False)
    """The logged pour (a pyarrow Table with the schema's columns) when logging was asked for."""

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict (traces and table excluded), plain Python numbers."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("traces", "table")}
        for k, v in d.items():
            if isinstance(v, (np.floating, np.integer, np.bool_)):
                d[k] = v.item()
        for k, v in d.items():
            if isinstance(v, float) and not math.isfinite(v):
                d[k] = None
        return d


_NO_BIOTAC_ROW = np.full((2, 19), np.nan)
"""Recorded electrodes on an arm without BioTacs."""


class _Recorder:
    """Per-tick traces for plots: F/T weight, true poured weight, wrist angle, raw wrist torques,
    electrodes. Lists of floats/arrays are appended and stacked once at the end."""

    def __init__(self, cell: SimCell, source_ml: float):
        self.cell = cell
        self.source_ml = source_ml
        self.rows: list[tuple] = []
        self.bt: list[np.ndarray] = []

    def __call__(self, snap, state: int = 0, feedback_n: float = math.nan, reference_n: float = math.nan) -> None:
        c = self.cell
        self.rows.append((snap.t, float(snap.ft[-1, 2]) if len(snap.ft) else math.nan,
                          c.poured_n_true(self.source_ml), snap.tilt, float(snap.tau[-1, WRIST_JOINT]),
                          float(snap.tau[-1, WRIST_JOINT - 1]), state, feedback_n, reference_n,
                          c.info.tilt_true))
        self.bt.append(snap.biotac[-1] if len(snap.biotac) else _NO_BIOTAC_ROW)

    def arrays(self) -> dict[str, np.ndarray]:
        if not self.rows:
            return {}
        r = np.array(self.rows)
        names = ["t", "ft_fz_n", "true_poured_n", "wrist_tilt_rad", "tau7_nm", "tau6_nm", "state",
                 "feedback_n", "reference_n", "container_tilt_rad"]
        out = {n: r[:, i] for i, n in enumerate(names)}
        out["biotac"] = np.stack(self.bt)
        return out


def feedbacks_for(world: WorldConfig) -> tuple[str, ...]:
    """The feedback sources the world's arm can use (no tactile ones without tactile fingertips)."""
    if arm_spec(world.arm).has_tactile:
        return FEEDBACKS
    return tuple(k for k in FEEDBACKS if k not in TACTILE_FEEDBACKS)


def check_feedback_for_arm(kind: str, world: WorldConfig) -> None:
    """One clear :class:`ConfigError` when ``kind`` needs BioTacs that the world's arm lacks."""
    if kind in TACTILE_FEEDBACKS and not arm_spec(world.arm).has_tactile:
        raise ConfigError(f"feedback {kind!r} needs the BioTac fingertips, which the {world.arm.name} arm "
                          f"({arm_spec(world.arm).title}) does not have; valid sources on {world.arm.name} are "
                          f"{list(feedbacks_for(world))}")


def make_feedback(kind: str, cell: SimCell, models: dict | None = None,
                  source_ml: float | None = None) -> WeightFeedback:
    """The poured-weight feedback source ``kind`` (one of :data:`FEEDBACKS`) for this cell.

    Analytical Fz and the learned estimators use the *nominal* model's Jacobian.
    """
    if kind not in FEEDBACKS:
        raise ConfigError(f"unknown feedback {kind!r}; valid feedback sources are {list(FEEDBACKS)}")
    check_feedback_for_arm(kind, cell.config)
    if kind == "ft":
        fp = cell.config.ft_plate
        return FTFeedback(delay_s=plate_delay_s(fp.cutoff_hz, fp.filter_order))
    wrench = EndEffectorWrench(cell.nominal).wrench
    if kind == "analytical-fz":
        return AnalyticalFzFeedback(wrench)
    if not models or kind not in models:
        have = sorted(models) if models else []
        raise ConfigError(
            f"feedback {kind!r} needs a trained {kind} estimator; give --models DIR with a {kind}/ "
            f"checkpoint (found: {have or 'none'}); train one with `pourfeel train`"
        )
    est = models[kind]
    trained_on = getattr(est, "info", {}).get("arm")  # None: a checkpoint from before arms were recorded
    if trained_on is not None and trained_on != cell.config.arm.name:
        raise ConfigError(f"the {kind} estimator was trained on {trained_on} data but this cell holds the "
                          f"{cell.config.arm.name} arm; use models trained with --arm {cell.config.arm.name}")
    if kind == "hybrid":
        from pourfeel.control.hybrid import HybridFeedback

        return HybridFeedback(est, wrench, source_n=None if source_ml is None else ml_to_newton(source_ml))
    cols = {"tactile": schema.TACTILE_FEATURES, "proprioceptive": schema.PROPRIOCEPTIVE_FEATURES,
            "multimodal": schema.MULTIMODAL_FEATURES}[kind]
    # the estimators learn the plate's signal a fall time later: it lags the water that has left
    # by the plate's filter less the fall, and the 100 ms feature windows add half theirs
    fp = cell.config.ft_plate
    fall = float(fall_time(cell.lip_height_above_receiver(cell.waypoints["pour"], 0.0)))
    delay = 0.05 + max(plate_delay_s(fp.cutoff_hz, fp.filter_order) - fall, 0.0)
    return LearnedFeedback(est.predict_one, FeatureBuilder(list(cols), wrench_fn=wrench), name=kind,
                           delay_s=delay)


def held_scale(cell: Any, params: ControllerParams) -> HeldWeight | None:
    """The arm's own weighing of the held water, for the fast approach (None otherwise)."""
    if params.approach != "fast":
        return None
    return HeldWeight(cell.nominal, cell.config.source_container.empty_mass_kg)


def weigh_at_pour_pose(world: WorldConfig, source_ml: float, seed: int = 0, sigma_ml: float = 0.0) -> Any:
    """The held water as the fast approach weighs it: a cell with ``source_ml`` at the pour pose,
    the 100 ms windows filled, then 1 s (the paper's baseline) of still samples into
    :class:`HeldWeight`. Returns its :class:`~pourfeel.control.approach.FillEstimate`."""
    cell = SimCell(world, source_ml=source_ml, seed=seed)
    cell.go_to_pour_pose()
    robot = SimRobot(cell)
    scale = HeldWeight(cell.nominal, world.source_container.empty_mass_kg)
    for _ in range(20):
        robot.read()
        robot.tick()
    for _ in range(round(1.0 / cell.dt)):
        snap = robot.read()
        scale.push(snap.q, snap.tau.mean(axis=0))
        robot.tick()
    return scale.fill(sigma_ml)


def cup_model(cell: SimCell, params: ControllerParams) -> CupModel | None:
    """The controller's model of the source cup when its stop or approach needs one."""
    if params.stop == "paper" and params.approach == "paper":
        return None
    return CupModel(cell.container, params.outflow)


def _finish(cell: SimCell, source_ml: float, target_ml: float | None, outcome: str, feedback: str,
            detail: str, duration_s: float, wall0: float, rec: _Recorder | None, seed: int) -> PourResult:
    cell.settle_liquid()
    cell.return_to_fixture()
    tot = cell.totals_ml()
    poured = tot["received_ml"]
    onset = cell.onset_tilt_true
    return PourResult(
        target_ml=target_ml,
        poured_ml=poured,
        error_ml=None if target_ml is None else poured - target_ml,
        spilled_ml=tot["spilled_ml"],
        remaining_ml=tot["source_ml"],
        all_poured=tot["source_ml"] < ALL_POURED_ML,
        onset_angle_deg=None if math.isnan(onset) else math.degrees(onset),
        duration_s=duration_s,
        sim_time_s=cell.t,
        wall_time_s=time.perf_counter() - wall0,
        outcome=outcome,
        feedback=feedback,
        detail=detail,
        source_ml=source_ml,
        seed=seed,
        traces=rec.arrays() if rec else {},
    )


def closed_loop_pour(
    world: WorldConfig | None = None,
    *,
    source_ml: float,
    target_ml: float,
    speed_mlps: float,
    feedback: str = "ft",
    models: dict | None = None,
    location: str | tuple[float, float] = "trained",
    grasp: Any = "trained",
    seed: int = 0,
    kp: float | None = None,
    ki: float | None = None,
    kd: float | None = None,
    controller: ControllerParams | None = None,
    log: bool = False,
    record: bool = False,
    view: Any = None,
) -> PourResult:
    """One closed-loop pour (paper Fig. 2) fed by ``feedback``.

    Refused before anything moves (``PourRefused``) when the target exceeds the source or the
    receiver's capacity. With a ``logger`` (:class:`~pourfeel.data.logger.PourLogger`) the pour is
    logged as the paper's campaign does: 1 s baseline, 2 s before the tilt, 4 s after the target.
    A ``view`` (:class:`~pourfeel.live.PourView`) is fed every control tick; it only reads.
    """
    wall0 = time.perf_counter()
    world = world or WorldConfig()
    check_feedback_for_arm(feedback, world)  # before anything is built
    # the BioTacs are simulated only when something reads them (a tactile estimator, the log,
    # the recorded traces); the other sensors' noise does not depend on it
    tactile = feedback in ("tactile", "multimodal") or log or record
    cell = SimCell(world, source_ml=source_ml, location=location, grasp=grasp, seed=seed, tactile=tactile)
    check_pour_request(source_ml, target_ml, cell.receiver_capacity_ml, speed_mlps=speed_mlps)
    fb = make_feedback(feedback, cell, models, source_ml=source_ml)
    cp = controller or ControllerParams()
    gains = cp.pid
    changes = {k: v for k, v in (("kp", kp), ("ki", ki), ("kd", kd)) if v is not None}
    if changes:
        cp = dataclasses.replace(cp, pid=dataclasses.replace(gains, **changes))
    ctl = PourController(cp, control_period=cell.dt, cup=cup_model(cell, cp))
    robot = SimRobot(cell)
    logger = None
    if log:

        # the logged EE wrench uses the nominal model: what the robot itself can compute; the
        # logged lip height comes from the same kinematics at the same q
        ee = EndEffectorWrench(cell.nominal)
        logger = PourLogger(ee.wrench, lip=_lip_height_of(cell, ee))
    cell.go_to_pour_pose()
    rec = _Recorder(cell, source_ml) if record else None
    # fill the 100 ms windows before the baseline starts
    for _ in range(20):
        snap = robot.read()
        fb.update(snap)
        if logger is not None:
            logger.tick(snap)
        robot.tick()
    extras = TickExtras() if logger is not None else None

    def on_tick(snap, reading, c: PourController) -> None:
        if logger is not None:
            logger.follow(snap.t - cell.dt, c.state == State.TILT, c.stop_t if c.outcome is not None else None)
            _fill_extras(extras, cell, snap, c, reading.value_n, source_ml, logger)
            logger.tick(snap, extras)
        if rec is not None:
            rec(snap, int(c.state), reading.value_n, c.reference_n)
        if view is not None:
            view.controller_tick(snap, reading, c)

    if view is not None:
        view.begin(cell=cell, target_ml=target_ml, source_ml=source_ml, feedback=feedback)
    trace = run_pour(robot, ctl, fb, ml_to_newton(target_ml), pour_rate_nps=ml_to_newton(speed_mlps),
                     source_n=ml_to_newton(source_ml), baseline_s=1.0, pre_tilt_s=2.0, callback=on_tick,
                     scale=held_scale(cell, cp))
    if logger is not None:
        # logging goes on for 4 s after the target, the wrist upright and still
        n_max = int(10.0 / cell.dt)
        k = 0
        while logger.target_marked and not logger.done and k < n_max:
            robot.tick()
            snap = robot.read()
            robot.command_wrist_velocity(0.0)
            _fill_extras(extras, cell, snap, ctl, math.nan, source_ml, logger)
            logger.tick(snap, extras)
            k += 1
    duration = (trace.done_t - trace.start_t) if trace.done_t == trace.done_t else cell.t - trace.start_t
    res = _finish(cell, source_ml, target_ml, str(trace.outcome), feedback, trace.detail, duration,
                  wall0, rec, seed)
    if logger is not None:
        res.table = logger.to_table()
    if view is not None:
        view.end(res.to_json())
    return res


def _lip_height_of(cell: SimCell, ee: EndEffectorWrench) -> LipHeight:
    """:meth:`SimCell.lip_height_above_receiver`'s arithmetic with the lip from ``ee``'s kinematics
    (the same nominal model, so the same lip position bit for bit), which the logged wrench at
    the same q then reuses: one ``mj_kinematics`` per logged tick instead of two."""
    return LipHeight(ee, cell.nominal.site("lip").id, WATER_DENSITY * GRAVITY,
                     math.pi * cell.cell.receiver.inner_radius**2, cell.cell.receiver_bottom_z)


_ROWS_FROM = Phase.PRE_TILT
"""The logger writes rows (and reads the tick's extras) from this phase on."""


def _fill_extras(ex, cell: SimCell, snap, c: PourController, feedback_n: float, source_ml: float,
                 logger) -> None:
    """Per-tick values the logger needs from the world and the controller (left as they are on
    the ticks where it writes no row: idle, the baseline, done)."""
    phase = logger.phase
    if phase < _ROWS_FROM or phase is Phase.DONE:
        return
    ft = snap.ft
    fz = float(ft[-1, 2]) if ft.shape[0] else 0.0
    base = logger.ft_fz_baseline
    fz0 = base if base == base else fz
    if logger.computes_lip:  # from the weight received
        ex.received_n = fz - fz0
    else:
        ex.lip_height_m = cell.lip_height_above_receiver(snap.q, fz - fz0)
    ex.true_poured_n = cell.poured_n_true(source_ml)
    st = c.state
    done = st == State.DONE
    ex.state = int(State.RETURN) if done else int(st)
    ex.feedback_n = feedback_n
    ex.reference_n = c.reference_n
    ex.wrist_cmd = 0.0 if done else c.command


def open_loop_pour(
    world: WorldConfig | None = None,
    *,
    source_ml: float,
    tilt_speed_dps: float = 5.0,
    max_tilt_deg: float | None = None,
    pour_ml: float | None = None,
    location: str | tuple[float, float] = "trained",
    grasp: Any = "trained",
    seed: int = 0,
    grasp_offset_extra_m: float = 0.0,
    perturb_grasp: bool = True,
    record: bool = True,
    view: Any = None,
) -> PourResult:
    """Tilt the wrist at a constant speed until ``max_tilt_deg`` (or until ``pour_ml`` has left the
    source, by the simulator's truth), return upright with a trapezoid, put the container back.
    A ``view`` (:class:`~pourfeel.live.PourView`) is fed every tick; it only reads."""
    if (max_tilt_deg is None) == (pour_ml is None):
        max_tilt_deg = 90.0 if pour_ml is None else None
    if max_tilt_deg is not None and not 0.0 < max_tilt_deg <= 150.0:
        raise ConfigError(f"max_tilt_deg = {max_tilt_deg} is out of range; valid range is (0, 150] deg")
    if not 0.1 <= tilt_speed_dps <= 70.0:
        raise ConfigError(f"tilt_speed_dps = {tilt_speed_dps} is out of range; valid range is [0.1, 70] deg/s "
                          "(the wrist's limit is 70 deg/s)")
    if pour_ml is not None and not 0.0 < pour_ml <= source_ml:
        raise ConfigError(f"pour_ml = {pour_ml} must be in (0, source_ml = {source_ml}]")
    wall0 = time.perf_counter()
    world = world or WorldConfig()
    cell = SimCell(world, source_ml=source_ml, location=location, grasp=grasp, seed=seed,
                   perturb_grasp=perturb_grasp, grasp_offset_extra_m=grasp_offset_extra_m)
    cell.go_to_pour_pose()
    rec = _Recorder(cell, source_ml) if record else None
    omega = math.radians(tilt_speed_dps)
    t_start = cell.t
    if view is not None:
        view.begin(cell=cell, source_ml=source_ml, feedback="open loop")
    for _ in range(int(1.0 / cell.dt)):  # hold still 1 s (a baseline for the plots)
        snap = cell.tick()
        if rec:
            rec(snap)
        if view is not None:
            view.tick(snap, state=0, command=0.0)
    limit = math.radians(max_tilt_deg) if max_tilt_deg is not None else math.radians(150.0)
    outcome = "max_tilt_reached" if max_tilt_deg is not None else "source_empty"
    n_max = int((limit / omega + 5.0) / cell.dt)
    for _ in range(n_max):
        if cell.tilt >= limit:
            break
        if pour_ml is not None and newton_to_ml(cell.poured_n_true(source_ml)) >= pour_ml:
            outcome = "pour_ml_reached"
            break
        cell.command_wrist_velocity(omega)
        snap = cell.tick()
        if rec:
            rec(snap, 1)
        if view is not None:
            view.tick(snap, state=1, command=omega)
    # trapezoidal return upright, with the closed-loop controller's return settings
    from pourfeel.control.profiles import Trapezoid

    rp = ControllerParams()
    ret = Trapezoid(cell.tilt, 0.0, rp.return_speed, rp.return_accel, v0=omega)
    t0 = cell.t
    for _ in range(int((ret.duration + 2.0) / cell.dt)):
        x, v = ret.sample(cell.t - t0 + cell.dt)
        cmd = v + rp.return_gain * (x - cell.tilt)
        cell.command_wrist_velocity(cmd)
        snap = cell.tick()
        if rec:
            rec(snap, 3)
        if view is not None:
            view.tick(snap, state=3, command=cmd)
        if cell.t - t0 > ret.duration and abs(cell.tilt) < math.radians(0.5):
            break
    cell.command_wrist_velocity(0.0)
    for _ in range(int(2.0 / cell.dt)):  # hold: the tail drains, the F/T settles
        snap = cell.tick()
        if rec:
            rec(snap, 4)
        if view is not None:
            view.tick(snap, state=4, command=0.0)
    res = _finish(cell, source_ml, None, outcome, "open-loop", "", cell.t - t_start, wall0, rec, seed)
    if view is not None:
        view.end(res.to_json())
    return res


def load_models_dir(path: str | Path | None) -> Mapping[str, Any] | None:
    """The trained estimators of a models folder, keyed by kind (``None``: no folder given).

    The folder is checked now (missing, a file, no ``<kind>/`` inside: a CheckpointError); each
    estimator is read when a pour first asks for it, so a broken ``tactile/`` checkpoint fails
    only a tactile pour, with one line naming the file.
    """
    if path is None:
        return None
    from pourfeel.estimators.checkpoint import ModelsFolder

    return ModelsFolder(path)
