"""Beyond the paper's controller: noise-following safety limits, the predictive stop, the fast
approach. The paper's own rules are the defaults and are tested in test_controller.py."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from pourfeel.control.approach import ApproachParams, FastApproach
from pourfeel.control.controller import ControllerParams, Outcome, PourController, State
from pourfeel.control.feedback import FeedbackReading
from pourfeel.control.outflow import CupModel
from pourfeel.control.profiles import Trapezoid
from pourfeel.errors import ConfigError
from pourfeel.pour import closed_loop_pour, weigh_at_pour_pose
from pourfeel.robot.base import SensorSnapshot
from pourfeel.sim.container import Container
from pourfeel.sim.world import WorldConfig
from pourfeel.units import ml_to_m3, ml_to_newton

DT = 0.01


def _snap(t: float, tilt: float = 0.0) -> SensorSnapshot:
    z7 = np.zeros(7)
    return SensorSnapshot(t=t, q=z7.copy(), dq=z7.copy(), tau=np.zeros((0, 7)), tau_t=np.zeros(0),
                          ft=np.zeros((0, 6)), ft_t=np.zeros(0), biotac=np.zeros((0, 2, 19)),
                          biotac_t=np.zeros(0), tilt=tilt)


def _held(noise_n: float, n: int = 200, seed: int = 0) -> PourController:
    """A controller that has watched a still hold of white noise ``noise_n`` [N], then started."""
    rng = np.random.default_rng(seed)
    c = PourController(ControllerParams(), control_period=DT)
    c.reset_hold()
    for k in range(n):
        c.observe_hold(FeedbackReading(k * DT, float(rng.normal(0.0, noise_n)), True))
    c.start(n * DT, target_n=1.0, source_n=2.2)
    return c


def test_default_noise_keeps_the_papers_fixed_limits():
    p = ControllerParams()
    c = _held(0.01)
    assert c.noise["scaled"] == 0.0
    assert c._lo == p.min_plausible_n and c._max_rate == p.max_feedback_rate_nps
    assert c.onset.threshold == p.onset.threshold_nps


def test_a_noisy_source_gets_limits_that_follow_its_noise_and_pours():
    c = _held(0.12)  # ~ Analytical Fz at 6-10x the default torque noise
    p = ControllerParams()
    assert c.noise["scaled"] == 1.0
    assert c._max_rate > 8.0 * 0.12 * math.sqrt(2) / DT * 0.8  # sample-to-sample std ~ sqrt(2) sigma / dt
    assert c._lo < p.min_plausible_n
    assert c.onset.threshold > p.onset.threshold_nps
    # the readings it was measured on no longer trip the checks
    rng = np.random.default_rng(5)
    for k in range(300):
        t = 2.0 + k * DT
        c.step(FeedbackReading(t, float(rng.normal(0.0, 0.12)), True), _snap(t, tilt=0.002 * k))
        assert c.outcome in (None, Outcome.TARGET_REACHED), c.detail
        if c.outcome is not None:
            break


def test_the_same_noise_under_the_fixed_limits_aborts():
    """What the noise-following limits fix: a pour that starts without a measured hold keeps the
    fixed limits, and noise of 0.12 N trips the 20 N/s jump check at once."""
    c = PourController(ControllerParams(), control_period=DT)
    c.start(0.0, target_n=1.0, source_n=2.2)
    rng = np.random.default_rng(5)
    for k in range(100):
        t = k * DT
        c.step(FeedbackReading(t, float(rng.normal(0.0, 0.12)), True), _snap(t))
        if c.outcome is not None:
            break
    assert c.outcome == Outcome.FEEDBACK_IMPLAUSIBLE


def test_a_broken_source_is_still_stopped():
    c = _held(0.12)
    c.step(FeedbackReading(2.0, 0.0, True), _snap(2.0))
    c.step(FeedbackReading(2.01, 2.5, True), _snap(2.01))  # +2.5 N in one tick: 250 N/s
    assert c.outcome == Outcome.FEEDBACK_IMPLAUSIBLE and "jumped" in c.detail
    far = _held(0.5)  # a spread of 0.5 N (~50 ml) over a still hold: not a working estimator
    far.step(FeedbackReading(2.0, 0.0, True), _snap(2.0))
    assert far.outcome == Outcome.FEEDBACK_IMPLAUSIBLE and "too noisy" in far.detail
    assert far.state == State.RETURN or far.state == State.DONE


def test_predictive_stop_and_fast_approach_need_the_cups_model():
    for kw in ({"stop": "predictive"}, {"approach": "fast"}):
        with pytest.raises(ConfigError, match="cup"):
            PourController(ControllerParams(**kw), control_period=DT)


# -- the outflow model -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cup() -> CupModel:
    return CupModel(Container())


def test_head_for_flow_inverts_the_weir(cup):
    th = math.radians(75)
    for q_ml in (5.0, 30.0, 90.0):
        h = cup.head_for_flow(ml_to_m3(q_ml), th)
        assert cup.flow(h, th) == pytest.approx(ml_to_m3(q_ml), rel=1e-6)
    assert cup.head_for_flow(0.0, th) == cup.params.hold_head_m


def test_tail_grows_with_the_flow_and_shrinks_with_a_faster_return(cup):
    th = math.radians(75)
    slow = Trapezoid(th, 0.0, 0.4, 2.0)
    fast = Trapezoid(th, 0.0, 1.2, 9.0)
    tails = [cup.tail_m3(ml_to_m3(q), th, slow) for q in (10.0, 40.0, 80.0)]
    assert 0.0 < tails[0] < tails[1] < tails[2]
    assert cup.tail_m3(ml_to_m3(40.0), th, fast) < tails[1]
    assert cup.tail_m3(0.0, th, slow) == 0.0
    # the tail cannot exceed what stands above the lip: head times surface area, plus what flows
    # while the surface still stands above the lip at the stop's head (bounded by flow x duration)
    assert tails[2] < ml_to_m3(80.0) * slow.duration


def test_remaining_adds_the_unseen_water(cup):
    th = math.radians(70)
    ret = Trapezoid(th, 0.0, 0.8, 4.0)
    q = ml_to_newton(40.0)
    base = cup.remaining_n(q, 0.0, th, ret)
    assert cup.remaining_n(q, 0.02, th, ret) == pytest.approx(base + 0.02, abs=0.002)
    assert cup.remaining_n(-1.0, 0.01, th, ret) == 0.01


# -- the fast approach ---------------------------------------------------------------------


def test_fast_approach_profile_respects_its_limits_and_lands_on_the_slow_speed():
    p = ApproachParams()
    fa = FastApproach(p, switch_tilt=0.9, tilt_speed=0.07, dt=DT)
    tilt, prev, cmds = 0.0, 0.0, []
    while tilt < 0.9:
        v = fa.command(tilt)
        assert v <= p.speed + 1e-12
        assert v - prev <= p.accel * DT + 0.07 + 1e-12  # the first tick may jump to the slow speed
        cmds.append(v)
        prev = v
        tilt += v * DT
        assert len(cmds) < 1000
    assert max(cmds) == pytest.approx(p.speed)
    assert fa.command(0.95) == 0.07
    # braking: within one tick of the switch the wrist is near the slow speed
    assert cmds[-1] < 0.07 + 2.0 * p.accel * DT * 3


def test_fast_approach_switches_short_of_the_upper_fills_onset(cup):
    cp = ControllerParams(approach="fast")
    c = PourController(cp, control_period=DT, cup=cup)
    c.start(0.0, target_n=1.0, source_n=ml_to_newton(220.0))
    f = cp.fast
    upper = ml_to_m3(220.0 + f.sigma_k * f.fill_sigma_ml)
    assert c.fast_until == pytest.approx(cup.onset_angle(upper) - f.margin)
    assert c.fast_until < cup.onset_angle(ml_to_m3(220.0))
    no_fill = PourController(cp, control_period=DT, cup=cup)
    no_fill.start(0.0, target_n=1.0)  # no stated fill: the paper's approach
    assert math.isnan(no_fill.fast_until)


# -- in the simulated cell -----------------------------------------------------------------


@pytest.fixture(scope="module")
def pours():
    w = WorldConfig()
    out = {}
    for stop, approach in (("paper", "paper"), ("predictive", "paper"), ("predictive", "fast")):
        cp = ControllerParams(stop=stop, approach=approach)
        out[stop, approach] = [
            closed_loop_pour(w, source_ml=220.0, target_ml=120.0, speed_mlps=s, feedback="ft", seed=3,
                             controller=cp)
            for s in (45.0, 80.0)
        ]
    return out


def test_predictive_stop_removes_most_of_the_plates_overshoot(pours):
    paper = [r.error_ml for r in pours["paper", "paper"]]
    pred = [r.error_ml for r in pours["predictive", "paper"]]
    assert min(paper) > 4.0  # the paper's rule over-pours with the plate: in flight plus tail
    assert all(abs(e) < 0.6 * p for e, p in zip(pred, paper, strict=True)), (paper, pred)
    assert all(r.outcome == "target_reached" and r.spilled_ml == 0.0 for r in pours["predictive", "paper"])


def test_fast_approach_shortens_the_pour_without_a_splash(pours):
    for slow, fast in zip(pours["predictive", "paper"], pours["predictive", "fast"], strict=True):
        assert fast.duration_s < 0.75 * slow.duration_s
        assert fast.spilled_ml == 0.0 and fast.outcome == "target_reached"
        assert abs(fast.error_ml) < 6.0


def test_stated_fill_under_by_its_uncertainty_reaches_the_slow_phase_before_the_lip():
    """The margin follows the fill's uncertainty: 3 sigma too little water stated still switches
    to the slow tilt before the flow starts."""
    from pourfeel.control.controller import run_pour
    from pourfeel.pour import cup_model, make_feedback
    from pourfeel.sim.world import SimCell, SimRobot

    w = WorldConfig()
    cp = ControllerParams(approach="fast")
    true_ml = 260.0
    stated = true_ml - cp.fast.sigma_k * cp.fast.fill_sigma_ml
    cell = SimCell(w, source_ml=true_ml, seed=4)
    fb = make_feedback("ft", cell)
    ctl = PourController(cp, control_period=cell.dt, cup=cup_model(cell, cp))
    robot = SimRobot(cell)
    cell.go_to_pour_pose()
    for _ in range(20):
        fb.update(robot.read())
        robot.tick()
    run_pour(robot, ctl, fb, ml_to_newton(100.0), pour_rate_nps=ml_to_newton(45.0),
             source_n=ml_to_newton(stated), baseline_s=1.0, pre_tilt_s=2.0)
    assert cell.liquid.onset_tilt is not None and ctl.fast_until == ctl.fast_until
    assert cell.liquid.onset_tilt > ctl.fast_until  # the flow began in the slow phase


def test_controller_params_round_trip_the_new_choices():
    cp = dataclasses.replace(ControllerParams(), stop="predictive", approach="fast")
    assert cp.stop == "predictive" and cp.approach == "fast"
    with pytest.raises(ConfigError):
        ControllerParams(stop="early").validate()


# -- weighing the fill with the arm -------------------------------------------------------


def test_held_weight_is_the_water_when_the_sensors_are_ideal():
    """The weighing's physics: with error-free torque sensors and the true model equal to the
    nominal one, J^{+T} of the torques less the arm's own load is the cup and its water."""
    from pourfeel.sim.arm import PerturbationParams
    from pourfeel.sim.sensors import TorqueSensorParams

    ideal = dataclasses.replace(WorldConfig(), torque_sensors=TorqueSensorParams.ideal(),
                                truth=PerturbationParams(mass_rel_std=0.0, com_std=0.0))
    for fill in (150.0, 300.0):
        est = weigh_at_pour_pose(ideal, fill, sigma_ml=10.0)
        assert est is not None and abs(est.volume_m3 * 1e6 - fill) < 15.0, est
        assert est.sigma_m3 >= 10e-6


def test_a_stated_fill_the_weighing_contradicts_gets_the_papers_approach(cup):
    from pourfeel.control.approach import FillEstimate

    cp = ControllerParams(approach="fast")
    c = PourController(cp, control_period=DT, cup=cup)
    c.start(0.0, target_n=0.5, source_n=ml_to_newton(100.0),
            fill=FillEstimate(ml_to_m3(100.0 + 700.0), ml_to_m3(cp.fast.weigh_sigma_ml)))
    assert math.isnan(c.fast_until) and "differ by 700 ml" in c.fast_note
    agree = PourController(cp, control_period=DT, cup=cup)
    agree.start(0.0, target_n=1.0, source_n=ml_to_newton(220.0),
                fill=FillEstimate(ml_to_m3(260.0), ml_to_m3(cp.fast.weigh_sigma_ml)))
    assert agree.fast_until == agree.fast_until and 220e-6 < agree.fill_m3 < 222e-6  # the stated fill dominates
    alone = PourController(cp, control_period=DT, cup=cup)
    alone.start(0.0, target_n=1.0, fill=FillEstimate(ml_to_m3(220.0), ml_to_m3(cp.fast.weigh_sigma_ml)))
    # only the weighed fill: its 165 ml uncertainty pulls the switch far earlier than a stated fill's
    assert (math.isnan(alone.fast_until) or alone.fast_until < agree.fast_until - 0.2)
