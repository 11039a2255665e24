"""The paper's campaign on hardware: one logged, scale-fed pour per trial, as in simulation.

Same trial sampling (:func:`pourfeel.data.campaign.sample_trial`), logger
(:class:`~pourfeel.data.logger.PourLogger`: 1 s baseline, 2 s before the tilt, 4 s after the
target), ground-truth shift (computed from the logged ``ft_fz`` and lip height when the dataset
is read) and dataset format (:func:`~pourfeel.data.campaign.run_campaign`: one Parquet file per
trial, resumable, a failed or aborted trial recorded and redone on resume). What changes:

* the arm is a :class:`~pourfeel.robot.hardware.HardwareRobot` (``--robot kortex:HOST``) and the
  receiver's F/T signal comes from the scale (``--scale ati:HOST``), put into the snapshots by
  :class:`~pourfeel.hardware.scale.ScaleRobot`;
* before each trial the operator is asked to fill the source and empty the receiver, and the
  scale must read the receiver empty and settled (then it is tared);
* the truth columns only a simulator knows (``true_poured_n``) are NaN; the result's
  ``poured_ml`` is the receiver weighed after the pour.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from pourfeel.control.controller import ControllerParams, PourController, State, run_pour
from pourfeel.control.feedback import FTFeedback
from pourfeel.data.campaign import CampaignParams, CampaignReport, TrialSpec, run_campaign
from pourfeel.data.logger import PourLogger, TickExtras
from pourfeel.hardware.scale import Scale, ScaleRobot
from pourfeel.kinematics import EndEffectorWrench
from pourfeel.robot.base import WRIST_JOINT
from pourfeel.robot.hardware import DriverFault
from pourfeel.sim.world import WorldConfig

Operator = Callable[[str], None]
"""Shows the operator a request and returns once it is done (the CLI waits for Enter)."""


class TrialAborted(RuntimeError):
    """A hardware trial stopped before its log was complete (recorded as failed; a resume redoes it)."""


def _prompt(spec: TrialSpec) -> str:
    return (f"trial {spec.index}: fill the source container with {spec.source_ml:.0f} ml, empty the receiver, "
            "put the cup in the gripper; then press Enter")


def run_hardware_trial(spec: TrialSpec, *, robot_factory: Callable[[], Any], scale: Scale, world: WorldConfig,
                       operator: Operator, transfer_speed: float = 0.5, drain_s: float = 2.0,
                       controller: ControllerParams | None = None, live: Any = None):
    """One campaign trial on the arm: (logged table, results), or :class:`TrialAborted`.

    ``controller``: the pour controller's settings (default the paper's); the trial's P and D
    gains replace its PID gains as in simulation. ``live``: a :class:`~pourfeel.live.LiveTarget`
    the pour's time series are streamed to (its own recording, ``trial_<index>``)."""
    from pourfeel.live import maybe_open

    with maybe_open(live, f"collect trial {spec.index} (hardware)", f"trial_{spec.index:05d}") as view:
        out = _hardware_trial(spec, robot_factory=robot_factory, scale=scale, world=world, operator=operator,
                              transfer_speed=transfer_speed, drain_s=drain_s, controller=controller, view=view)
        if view is not None:
            view.end(out[1])
        return out


def _hardware_trial(spec: TrialSpec, *, robot_factory: Callable[[], Any], scale: Scale, world: WorldConfig,
                    operator: Operator, transfer_speed: float, drain_s: float,
                    controller: ControllerParams | None, view: Any):
    from pourfeel.pour import cup_model, held_scale
    from pourfeel.robot.session import plan_pour

    operator(_prompt(spec))
    empty = scale.wait_empty_and_settled()
    scale.tare()
    # the plan (waypoints, limits, nominal model) does not depend on the feedback; the session's
    # planner takes only the ones a bare arm can run, and the scale-fed "ft" is not among them
    plan, cell = plan_pour(world, source_ml=spec.source_ml, target_ml=spec.target_ml,
                           speed_mlps=spec.speed_mlps, feedback="analytical-fz", controller=controller)
    cp = plan.controller
    cp = dataclasses.replace(cp, pid=dataclasses.replace(cp.pid, kp=spec.p_gain, kd=spec.d_gain, ki=0.0))
    robot = robot_factory()
    sr = ScaleRobot(robot, scale)
    wrench = EndEffectorWrench(cell.nominal).wrench
    logger = PourLogger(wrench)
    fb = FTFeedback()
    ctl = PourController(cp, control_period=robot.control_period, cup=cup_model(cell, cp))
    extras = TickExtras()

    def fill(snap, c: PourController, feedback_n: float) -> None:
        fz = float(snap.ft[-1, 2]) if len(snap.ft) else 0.0
        base = logger.baselines["ft_fz"] if logger.phase.value not in ("idle", "baseline") else fz
        fz0 = base if base == base else fz
        extras.lip_height_m = cell.lip_height_above_receiver(snap.q, fz - fz0)
        extras.true_poured_n = math.nan  # only a simulator knows what has left the cup
        extras.state = int(c.state) if c.state != State.DONE else int(State.RETURN)
        extras.feedback_n = feedback_n
        extras.reference_n = c.reference_n
        extras.wrist_cmd = c.command if c.state != State.DONE else 0.0

    def on_tick(snap, reading, c: PourController) -> None:
        logger.follow(snap.t - robot.control_period, c.state == State.TILT,
                      c.stop_t if c.outcome is not None else None)
        fill(snap, c, reading.value_n)
        logger.tick(snap, extras)
        if view is not None:
            view.controller_tick(snap, reading, c)

    q_up7 = float(plan.q_upright[WRIST_JOINT])
    if view is not None:
        view.begin(target_ml=spec.target_ml, source_ml=spec.source_ml, feedback="ft (scale)", robot="hardware")
    try:
        robot.connect()
        try:
            for name in ("pour",):
                robot.move_to_joints(np.asarray(plan.waypoints[name]), transfer_speed)
            q_meas = robot.joint_positions()
            q_up7 = float(q_meas[WRIST_JOINT])
            robot.set_pour_frame(q_meas, plan.tilt_sign)
            for _ in range(20):  # fill the 100 ms windows before the baseline
                snap = sr.read()
                fb.update(snap)
                logger.tick(snap)
                robot.command_wrist_velocity(0.0)
                robot.tick()
            # 2 s before the tilt as the paper logs, plus 5 ticks: a real clock's jitter must not make
            # the logged pre-tilt hold a few ms short
            trace = run_pour(sr, ctl, fb, spec.target_n, pour_rate_nps=spec.speed_nps, source_n=spec.source_n,
                             baseline_s=1.0, pre_tilt_s=2.0 + 5 * robot.control_period, callback=on_tick,
                             scale=held_scale(cell, cp))
            # the log goes on for 4 s after the target, the wrist upright and still
            k = 0
            while logger.target_marked and not logger.done and k < int(10.0 / robot.control_period):
                robot.tick()
                snap = sr.read()
                robot.command_wrist_velocity(0.0)
                fill(snap, ctl, math.nan)
                logger.tick(snap, extras)
                k += 1
            for _ in range(int(round(drain_s / robot.control_period))):
                robot.command_wrist_velocity(0.0)
                robot.tick()
        except DriverFault as exc:
            note = _make_safe(robot, q_up7, transfer_speed)
            raise TrialAborted(f"trial {spec.index} aborted: {exc.outcome}: {exc}; {note}") from None
        except KeyboardInterrupt:
            robot.command_wrist_velocity(0.0)
            _make_safe(robot, q_up7, transfer_speed)
            raise
    except DriverFault as exc:  # connect or the approach failed: nothing poured
        raise TrialAborted(f"trial {spec.index} aborted before the pour: {exc.outcome}: {exc}") from None
    finally:
        robot.close()
    if not logger.target_marked or not logger.done:
        raise TrialAborted(f"trial {spec.index} ended with {trace.outcome} before its log was complete")
    after = scale.wait_settled()
    table = logger.to_table()
    poured = after.mean_ml
    return table, {
        "target_ml": spec.target_ml, "poured_ml": poured, "error_ml": poured - spec.target_ml,
        "outcome": str(trace.outcome), "detail": trace.detail, "rows": table.num_rows,
        "onset_angle_deg": None if trace.onset_tilt != trace.onset_tilt else math.degrees(trace.onset_tilt),
        "duration_s": float(trace.done_t - trace.start_t) if trace.done_t == trace.done_t else None,
        "empty_before_ml": empty.mean_ml, "scale_std_after_ml": after.std_ml,
        "warnings": sorted(getattr(robot, "warnings", ())),
        "ground_truth_rmse_ml": None, "ground_truth_bias_ml": None,
    }


def _make_safe(robot, q_up7: float, speed: float) -> str:
    try:
        q = np.asarray(robot.joint_positions(), dtype=float).copy()
        q[WRIST_JOINT] = q_up7
        robot.move_to_joints(q, speed)
        return "wrist returned upright by the driver's motion"
    except BaseException as exc:  # noqa: BLE001 - whatever happens, the robot must stop
        robot.stop()
        return f"robot stopped by its driver (upright return failed: {exc})"


def collect_hardware(out_dir, params: CampaignParams, *, robot_factory: Callable[[], Any], scale: Scale,
                     world: WorldConfig | None = None, operator: Operator, robot_kind: str = "kortex",
                     controller: ControllerParams | None = None, progress: bool = False,
                     live: Any = None) -> CampaignReport:
    """Collect (or resume) the campaign on hardware into ``out_dir`` (one trial at a time);
    ``live``: each trial streamed to Rerun (:mod:`pourfeel.live`)."""
    from pourfeel.config import flatten

    world = world or WorldConfig()
    ident = dict(flatten(world))
    ident["hardware.robot"] = robot_kind
    ident["hardware.scale"] = "ati"
    with scale:
        return run_campaign(out_dir, params,
                            lambda spec: run_hardware_trial(spec, robot_factory=robot_factory, scale=scale,
                                                            world=world, operator=operator, controller=controller,
                                                            live=live),
                            workers=1, progress=progress, world_config_json=ident)


def hardware_eval_runner(*, robot_factory: Callable[[], Any], scale: Scale, operator: Operator,
                         params: Any = None, controller: ControllerParams | None = None,
                         robot_name: str = "", live: Any = None) -> Callable[..., Any]:
    """A ``trial_runner`` for :func:`pourfeel.evaluation.runner.evaluate`: each protocol trial is
    poured on the arm by the hardware session and weighed by the scale once it has settled.

    The scale is started by the caller (``with scale:``). A pour that a driver fault ended has no
    error (``error_ml`` None; the outcome and detail say why), as a refused one.
    """
    import time

    from pourfeel.errors import PourfeelError
    from pourfeel.evaluation.runner import TrialOutcome, trial_grasp, trial_location
    from pourfeel.live import maybe_open
    from pourfeel.robot.session import hardware_pour

    faults = ("driver_error", "robot_fault", "robot_state_stale", "robot_state_nan", "interrupted", "refused")

    def run(trial, index: int, source: str, world: WorldConfig, models, seed: int) -> TrialOutcome:
        t0 = time.perf_counter()
        loc = trial_location(trial)

        def failed(outcome: str, detail: str, duration=None) -> TrialOutcome:
            return TrialOutcome(trial.name, index, None, False, outcome, math.nan, None, trial.target_ml,
                                trial.source_ml, duration, time.perf_counter() - t0, 0, detail)

        operator(f"trial {trial.name} ({source}): fill the source container with {trial.source_ml:.0f} ml, empty "
                 f"the receiver and place it at {loc}, put the cup in the gripper; then press Enter")
        try:
            scale.wait_empty_and_settled()
            scale.tare()
            with maybe_open(live, f"{trial.name} ({source}, hardware)", f"{index:03d}_{trial.name}_{source}") as view:
                res = hardware_pour(robot_factory(), world, source_ml=trial.source_ml, target_ml=trial.target_ml,
                                    speed_mlps=trial.speed_mlps, feedback=source,
                                    models=dict(models) if models else None, location=loc,
                                    grasp=trial_grasp(trial, world), params=params, controller=controller,
                                    robot_name=robot_name, view=view)
                if view is not None:
                    view.end(res.to_json())
            if res.outcome in faults:
                return failed(res.outcome, res.detail, res.duration_s)
            after = scale.wait_settled()
        except PourfeelError as exc:
            return failed("error", f"{type(exc).__name__}: {exc}")
        poured = after.mean_ml
        return TrialOutcome(name=trial.name, index=index, error_ml=poured - trial.target_ml, all_poured=False,
                            outcome=res.outcome, spilled_ml=math.nan, poured_ml=poured, target_ml=trial.target_ml,
                            source_ml=trial.source_ml, duration_s=res.duration_s, wall_s=time.perf_counter() - t0,
                            seed=0, detail=res.detail)

    return run
