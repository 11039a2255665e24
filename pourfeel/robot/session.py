"""One pour on a real arm (or a served simulator) behind its vendor's driver, arm-agnostic.

The flow is the simulated pour's (:func:`pourfeel.pour.closed_loop_pour`) with the world replaced
by a :class:`~pourfeel.robot.hardware.HardwareRobot`:

1. plan, before anything connects: the cell's *nominal* model for the arm (the same
   :class:`~pourfeel.sim.world.SimCell` geometry the simulated pour uses, never stepped) gives the
   waypoints, the upright pour pose, the Jacobian for J^{+T} and the learned features; every
   waypoint, and the wrist over the controller's whole tilt range, is checked against the arm's
   joint limits with a margin (the max tilt is lowered to fit, or the pour refused);
2. connect, check the measured pose, move through the approach waypoints with the driver's own
   motions;
3. run the same :class:`~pourfeel.control.controller.PourController` with the same feedback,
   baseline and pre-tilt hold as in simulation (``run_pour``);
4. after any stop (the target, a controller safety outcome) the controller has put the wrist
   upright; after a driver fault or Ctrl-C at the pour pose the wrist is returned upright with
   the driver's own motion, or, if that fails, the robot is stopped by its driver (on the way to
   the pour pose, with the cup still upright, it is only stopped); ``safe_state`` says which
   (``upright``, ``stopped``, or ``not_moved`` when nothing had moved);
5. retreat through the retreat waypoints.

Without a scale the result knows the estimate at the stop, the outcome and the durations; the
pour keys of DESIGN.md that need the truth (``poured_ml``, ``error_ml``, ...) are ``None``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pourfeel.control.controller import (
    ControllerParams,
    PourController,
    check_pour_request,
    run_pour,
)
from pourfeel.errors import ConfigError, PourRefused
from pourfeel.robot.base import N_JOINTS, WRIST_JOINT, SensorSnapshot
from pourfeel.robot.hardware import DriverFault, HardwareRobot
from pourfeel.sim.world import SimCell, WorldConfig
from pourfeel.units import ml_to_newton, newton_to_ml

HARDWARE_FEEDBACKS = ("analytical-fz", "proprioceptive")
"""Feedback sources a bare arm can run: no receiver plate (``ft``) and, on the FR3, no BioTacs."""
APPROACH = ("pour",)
"""Default approach: one joint motion from where the robot is to the pour pose. The cell's other
waypoints (rest, fixture, grasp, lift) are kinematic in simulation and may turn the wrist far on
the way, which a filled cup must not do; give them explicitly only where the path is known safe."""
RETREAT: tuple[str, ...] = ()
MIN_TILT_RANGE = math.radians(60.0)
"""Smallest tilt range [rad] the joint limits may leave before a pour is refused."""


@dataclass(frozen=True)
class SessionParams:
    """How a hardware pour moves between waypoints and how careful it is.

    Attributes:
        transfer_speed: joint speed [rad/s] of the waypoint motions.
        limit_margin: distance [rad] every planned joint position keeps from its limits.
        settle_s: still hold [s] at the pour pose before the baseline (servo transients).
        drain_s: still hold [s] upright after the pour before the retreat (the tail drains).
        approach: waypoint names moved through before the pour (the last is the pour pose).
        retreat: waypoint names moved through after it.
    """

    transfer_speed: float = 0.5
    limit_margin: float = 0.05
    settle_s: float = 0.5
    drain_s: float = 2.0
    approach: tuple[str, ...] = APPROACH
    retreat: tuple[str, ...] = RETREAT

    def __post_init__(self) -> None:
        if not (0.01 <= self.transfer_speed <= 1.5):
            raise ConfigError(f"transfer_speed = {self.transfer_speed} is out of range; valid: 0.01 .. 1.5 rad/s")
        if not (0.0 <= self.limit_margin <= 0.5):
            raise ConfigError(f"limit_margin = {self.limit_margin} is out of range; valid: 0 .. 0.5 rad")
        for n in ("settle_s", "drain_s"):
            v = getattr(self, n)
            if not (math.isfinite(v) and 0.0 <= v <= 30.0):
                raise ConfigError(f"{n} = {v} is out of range; valid: 0 .. 30 s")
        if not self.approach or self.approach[-1] != "pour":
            raise ConfigError(f"approach {list(self.approach)} must end at the 'pour' waypoint")


@dataclass
class HardwarePourResult:
    """A pour on hardware: the pour keys of DESIGN.md (``None`` where a scale would be needed),
    the estimate at the stop, and how the robot was left."""

    target_ml: float | None
    estimate_ml: float | None
    outcome: str
    safe_state: str
    feedback: str
    detail: str = ""
    source_ml: float = 0.0
    duration_s: float | None = None
    robot_time_s: float | None = None
    wall_time_s: float = 0.0
    onset_angle_deg: float | None = None
    max_tilt_deg: float | None = None
    control_period_ms: dict[str, float | None] = field(default_factory=dict)
    """Wall time between the controller's reads [ms] (p50, p99, max, n), as the client saw it."""
    robot_period_ms: dict[str, float | None] = field(default_factory=dict)
    """Robot-clock time between the controller's reads [ms]: above the 10 ms control period
    when the client fell behind the robot."""
    robot: str = ""
    poured_ml: float | None = None
    error_ml: float | None = None
    spilled_ml: float | None = None
    remaining_ml: float | None = None
    all_poured: bool | None = None
    sim_time_s: float | None = None

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for k, v in d.items():
            if isinstance(v, float) and not math.isfinite(v):
                d[k] = None
        return d


@dataclass
class PourPlan:
    """What a hardware pour will do, computed before anything connects (``--dry-run`` prints it)."""

    waypoints: dict[str, list[float]]
    q_upright: np.ndarray
    tilt_sign: float
    joint_limits: list[list[float]]
    limit_margin: float
    max_tilt_rad: float
    controller: ControllerParams
    notes: list[str]

    def to_json(self) -> dict[str, Any]:
        c = self.controller
        return {
            "waypoints": self.waypoints,
            "tilt_sign": self.tilt_sign,
            "joint_limits_rad": self.joint_limits,
            "limit_margin_rad": self.limit_margin,
            "max_tilt_deg": math.degrees(self.max_tilt_rad),
            "wrist": {"tilt_speed_rad_s": c.tilt_speed, "return_speed_rad_s": c.return_speed,
                      "return_accel_rad_s2": c.return_accel, "max_duration_s": c.max_duration_s},
            "notes": self.notes,
        }


def _joint_limits(cell: SimCell) -> np.ndarray:
    """(7, 2) position limits [rad] of the cell's arm; +-inf for a continuous joint."""
    arm = getattr(cell, "arm", None)
    if arm is not None and hasattr(arm, "position_limits"):
        lim = np.asarray(arm.position_limits(cell.config.arm), dtype=float).reshape(N_JOINTS, 2)
        return np.where(np.isfinite(lim), lim, np.array([-np.inf, np.inf]))
    m = cell.nominal
    out = np.tile([-np.inf, np.inf], (N_JOINTS, 1))
    names = getattr(arm, "joint_names", tuple(f"joint_{i}" for i in range(1, N_JOINTS + 1)))
    for i, n in enumerate(names):
        j = m.joint(n)
        if m.jnt_limited[j.id]:
            out[i] = j.range
    return out


def check_joint_margins(q: np.ndarray, limits: np.ndarray, margin: float, what: str) -> None:
    """Refuse ``q`` [rad] (7,) closer than ``margin`` [rad] to a limit (``limits`` (7, 2))."""
    q = np.asarray(q, dtype=float)
    if not np.isfinite(q).all():
        raise PourRefused(f"{what}: joint positions {q.tolist()} are not finite")
    lo, hi = limits[:, 0] + margin, limits[:, 1] - margin
    bad = np.flatnonzero((q < lo) | (q > hi))
    if bad.size:
        i = int(bad[0])
        raise PourRefused(f"{what}: joint {i + 1} at {q[i]:.3f} rad is within {margin:.3f} rad of its limits "
                          f"[{limits[i, 0]:.3f}, {limits[i, 1]:.3f}]; valid: [{lo[i]:.3f}, {hi[i]:.3f}] rad")


def plan_pour(world: WorldConfig, *, source_ml: float, target_ml: float, speed_mlps: float,
              feedback: str, location: Any = "trained", grasp: Any = "trained",
              controller: ControllerParams | None = None, params: SessionParams | None = None,
              ) -> tuple[PourPlan, SimCell]:
    """The plan of a hardware pour and the nominal cell it comes from; refuses what cannot be done."""
    if feedback not in HARDWARE_FEEDBACKS:
        why = ("needs the receiver's F/T plate, which a bare arm does not have" if feedback == "ft"
               else "needs tactile fingertips" if feedback in ("tactile", "multimodal") else "is unknown")
        raise ConfigError(f"feedback {feedback!r} {why}; on a real robot use one of {list(HARDWARE_FEEDBACKS)}")
    sp = params or SessionParams()
    cell = SimCell(world, source_ml=source_ml, location=location, grasp=grasp, seed=0,
                   perturb_grasp=False, tactile=False)
    check_pour_request(source_ml, target_ml, cell.receiver_capacity_ml, speed_mlps=speed_mlps)
    for n in (*sp.approach, *sp.retreat):
        if n not in cell.waypoints:
            raise ConfigError(f"unknown waypoint {n!r}; valid: {sorted(cell.waypoints)}")
    limits = _joint_limits(cell)
    wps = {n: cell.waypoints[n] for n in dict.fromkeys((*sp.approach, *sp.retreat))}
    for n, q in wps.items():
        check_joint_margins(q, limits, sp.limit_margin, f"waypoint {n!r}")
    q_up = np.asarray(cell.waypoints["pour"], dtype=float)
    sign = float(getattr(getattr(cell, "arm", None), "tilt_sign", 1.0))
    cp = controller or ControllerParams()
    notes: list[str] = []
    # the wrist's room toward the tilt direction, inside the margin
    lo, hi = limits[WRIST_JOINT] + np.array([sp.limit_margin, -sp.limit_margin])
    room = (hi - q_up[WRIST_JOINT]) if sign > 0 else (q_up[WRIST_JOINT] - lo)
    if room < cp.max_tilt:
        if room < MIN_TILT_RANGE:
            raise PourRefused(f"joint 7 at the pour pose ({q_up[WRIST_JOINT]:.3f} rad) leaves only "
                              f"{math.degrees(room):.0f} deg of tilt inside its limits [{limits[WRIST_JOINT, 0]:.3f}, "
                              f"{limits[WRIST_JOINT, 1]:.3f}] rad (margin {sp.limit_margin} rad); at least "
                              f"{math.degrees(MIN_TILT_RANGE):.0f} deg are needed")
        notes.append(f"max tilt lowered from {math.degrees(cp.max_tilt):.1f} to {math.degrees(room):.1f} deg "
                     "by joint 7's limit")
        cp = dataclasses.replace(cp, max_tilt=float(room))
    plan = PourPlan(waypoints={n: np.asarray(q, dtype=float).tolist() for n, q in wps.items()}, q_upright=q_up,
                    tilt_sign=sign, joint_limits=limits.tolist(), limit_margin=sp.limit_margin,
                    max_tilt_rad=cp.max_tilt, controller=cp, notes=notes)
    return plan, cell


class _Timed:
    """The robot as the controller sees it, with the wall time of every read recorded."""

    def __init__(self, robot: HardwareRobot):
        self._r = robot
        self.control_period = robot.control_period
        self.wall: list[float] = []
        self.robot_t: list[float] = []

    def now(self) -> float:
        return self._r.now()

    def read(self) -> SensorSnapshot:
        snap = self._r.read()
        self.wall.append(time.perf_counter())
        self.robot_t.append(snap.t)
        return snap

    def command_wrist_velocity(self, omega: float) -> None:
        self._r.command_wrist_velocity(omega)

    def tick(self) -> None:
        self._r.tick()


def _period_stats(times: list[float]) -> dict[str, float | None]:
    """p50, p99 and max [ms] of the intervals between ``times`` [s]."""
    d = np.diff(np.asarray(times)) * 1e3
    if d.size == 0:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    return {"p50": float(np.percentile(d, 50)), "p99": float(np.percentile(d, 99)),
            "max": float(d.max()), "n": int(d.size)}


def _make_safe(robot: HardwareRobot, q_upright7: float, speed: float) -> tuple[str, str]:
    """After a fault: return the wrist upright with the driver's motion, else stop the robot.

    Returns (safe_state, note)."""
    try:
        q = np.asarray(robot.joint_positions(), dtype=float).copy()
        q[WRIST_JOINT] = q_upright7
        robot.move_to_joints(q, speed)
        return "upright", "wrist returned upright by the driver's motion"
    except BaseException as exc:  # noqa: BLE001 - whatever happens here, the robot must stop
        robot.stop()
        return "stopped", f"robot stopped by its driver (upright return failed: {exc})"


def hardware_pour(robot: HardwareRobot, world: WorldConfig, *, source_ml: float, target_ml: float,
                  speed_mlps: float, feedback: str, models: dict | None = None, location: Any = "trained",
                  grasp: Any = "trained", controller: ControllerParams | None = None,
                  params: SessionParams | None = None, robot_name: str = "", view: Any = None,
                  ) -> HardwarePourResult:
    """One closed-loop pour on ``robot`` (connected here, closed at the end).

    Raises only for what is refused before anything moves (``PourfeelError``); every fault after
    the connection becomes the result's ``outcome`` with the robot left upright or stopped.
    A ``view`` (:class:`~pourfeel.live.PourView`) is fed every control tick of the pour (its time
    series; no 3D cell on hardware); it only reads, and the caller ends it with the result.
    """
    from pourfeel.pour import cup_model, held_scale, make_feedback

    wall0 = time.perf_counter()
    sp = params or SessionParams()
    plan, cell = plan_pour(world, source_ml=source_ml, target_ml=target_ml, speed_mlps=speed_mlps,
                           feedback=feedback, location=location, grasp=grasp, controller=controller, params=sp)
    fb = make_feedback(feedback, cell, models)
    ctl = PourController(plan.controller, control_period=robot.control_period,
                         cup=cup_model(cell, plan.controller))

    seen: dict[str, float | None] = {"stop_n": None, "last_n": None, "onset": None, "t0": None, "t_done": None}

    def on_tick(snap, reading, c: PourController) -> None:
        v = reading.value_n
        seen["last_n"] = v if math.isfinite(v) else seen["last_n"]
        if seen["stop_n"] is None and c.stop_t == c.stop_t:
            seen["stop_n"] = v if math.isfinite(v) else seen["last_n"]
        if c.t_start == c.t_start:
            seen["t0"] = c.t_start
        if c.onset_tilt == c.onset_tilt:
            seen["onset"] = c.onset_tilt
        if c.done_t == c.done_t:
            seen["t_done"] = c.done_t
        if view is not None:
            view.controller_tick(snap, reading, c)

    def result(outcome: str, safe: str, detail: str, timed: _Timed | None = None) -> HardwarePourResult:
        est = seen["stop_n"] if seen["stop_n"] is not None else None
        dur = None
        if seen["t0"] is not None:
            t1 = seen["t_done"] if seen["t_done"] is not None else robot.now()
            dur = t1 - seen["t0"] if math.isfinite(t1 - seen["t0"]) else None
        return HardwarePourResult(
            target_ml=target_ml, estimate_ml=None if est is None else newton_to_ml(est), outcome=outcome,
            safe_state=safe, feedback=feedback, detail=detail, source_ml=source_ml, duration_s=dur,
            robot_time_s=None, wall_time_s=time.perf_counter() - wall0,
            onset_angle_deg=None if seen["onset"] is None else math.degrees(seen["onset"]),
            max_tilt_deg=math.degrees(plan.max_tilt_rad),
            control_period_ms=_period_stats(timed.wall) if timed else {},
            robot_period_ms=_period_stats(timed.robot_t) if timed else {}, robot=robot_name)

    try:
        robot.connect()
    except DriverFault as exc:
        robot.close()
        return result(exc.outcome, "not_moved", str(exc))
    except KeyboardInterrupt:
        robot.close()
        return result("interrupted", "not_moved", "Ctrl-C while connecting")
    t_robot0 = robot.now()
    timed = _Timed(robot)
    trace = None
    q_up7 = float(plan.q_upright[WRIST_JOINT])
    at_pour_pose = False  # before it, the cup is upright: a fault or Ctrl-C only stops the robot
    try:
        try:
            check_joint_margins(robot.joint_positions(), np.asarray(plan.joint_limits), sp.limit_margin,
                                "the robot's current pose")
            for name in sp.approach:
                robot.move_to_joints(np.asarray(plan.waypoints[name]), sp.transfer_speed)
            at_pour_pose = True
            q_meas = robot.joint_positions()
            q_up7 = float(q_meas[WRIST_JOINT])
            robot.set_pour_frame(q_meas, plan.tilt_sign)
            # hold still: servo transients decay, then fill the 100 ms windows before the baseline
            for _ in range(int(round(sp.settle_s / robot.control_period))):
                timed.read()
                robot.command_wrist_velocity(0.0)
                robot.tick()
            for _ in range(20):
                fb.update(timed.read())
                robot.command_wrist_velocity(0.0)
                robot.tick()
            if view is not None:
                view.begin(target_ml=target_ml, source_ml=source_ml, feedback=feedback, robot=robot_name)
            trace = run_pour(timed, ctl, fb, ml_to_newton(target_ml), pour_rate_nps=ml_to_newton(speed_mlps),
                             source_n=ml_to_newton(source_ml), baseline_s=1.0, pre_tilt_s=2.0, callback=on_tick,
                             scale=held_scale(cell, plan.controller))
        except PourRefused as exc:
            robot.stop()
            return result("refused", "not_moved", str(exc))
        except (DriverFault, KeyboardInterrupt) as exc:
            what, why = ((exc.outcome, str(exc)) if isinstance(exc, DriverFault) else ("interrupted", "Ctrl-C"))
            if at_pour_pose:
                robot.command_wrist_velocity(0.0)
                safe, note = _make_safe(robot, q_up7, sp.transfer_speed)
            else:  # on the way to the pour pose: stop where it is
                robot.stop()
                safe, note = "stopped", "robot stopped by its driver on the way to the pour pose"
            return result(what, safe, f"{why}; {note}", timed)
        # the controller ended upright; let the tail drain, then retreat
        outcome, detail = str(trace.outcome), trace.detail
        safe = "upright"
        if not trace.upright:  # the controller's return fell short: the driver finishes it
            safe, note = _make_safe(robot, q_up7, sp.transfer_speed)
            detail = f"{detail}; {note}"
            if safe != "upright":
                return result(outcome, safe, detail, timed)
        try:
            for _ in range(int(round(sp.drain_s / robot.control_period))):
                robot.command_wrist_velocity(0.0)
                robot.tick()
            t_end = robot.now()
            for name in sp.retreat:
                robot.move_to_joints(np.asarray(plan.waypoints[name]), sp.transfer_speed)
        except (DriverFault, KeyboardInterrupt) as exc:
            robot.stop()
            what = exc.outcome if isinstance(exc, DriverFault) else "interrupted"
            detail = f"{detail}; after the pour: {what}: {exc}; robot stopped by its driver"
            safe = "stopped"
            t_end = robot.now()
        res = result(outcome, safe, detail, timed)
        res.robot_time_s = t_end - t_robot0 if math.isfinite(t_end - t_robot0) else None
        return res
    finally:
        robot.close()


__all__ = ["HARDWARE_FEEDBACKS", "HardwarePourResult", "PourPlan", "PourRefused", "SessionParams",
           "check_joint_margins", "hardware_pour", "plan_pour"]
