"""FrankaRobot (franky-control) against the served FR3 cell on loopback: the limits it keeps,
the faults it turns into outcomes. The server runs in a thread of this process, so a test can
look at what the world did (joint velocities per 1 ms step) and break it on purpose."""

from __future__ import annotations

import math
import os
import sys
import threading
import time

import numpy as np
import pytest

from pourfeel.errors import PourfeelError
from pourfeel.robot.franka import FrankaRobot, check_state, import_franky
from pourfeel.robot.hardware import DriverFault, HardwareRobot

REQUIRED = os.environ.get("POURFEEL_REQUIRE_FRANKA") == "1"


def _have_franka() -> bool:
    try:
        import franky  # noqa: F401
        import franky_sim  # noqa: F401
    except ImportError:
        if REQUIRED:
            raise
        return False
    return True


needs_franka = pytest.mark.skipif(not _have_franka(), reason='the franka extra is not installed')


# ---------------------------------------------------------------------------- without franky
def test_missing_extra_is_one_line_naming_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "franky", None)  # import franky -> ImportError
    with pytest.raises(PourfeelError, match=r'pip install -e "\.\[franka\]"') as ei:
        import_franky()
    assert "\n" not in str(ei.value)
    r = FrankaRobot("172.16.0.2")  # constructing needs no driver
    with pytest.raises(PourfeelError, match="franky-control"):
        r.connect()


def test_missing_sim_extra_is_one_line(monkeypatch):
    from pourfeel.serve import import_franky_sim

    monkeypatch.setitem(sys.modules, "franky_sim", None)
    with pytest.raises(PourfeelError, match=r'pourfeel serve franka.*pip install -e "\.\[franka\]"'):
        import_franky_sim()


def test_franka_robot_is_a_hardware_robot_and_validates_its_settings():
    assert isinstance(FrankaRobot("127.0.0.1"), HardwareRobot)
    for kw, what in (({"dynamics_factor": 0.0}, "dynamics_factor"), ({"dynamics_factor": 1.5}, "dynamics_factor"),
                     ({"stale_after_s": 0.0}, "stale_after_s"), ({"hold_s": 5.0}, "hold_s")):
        with pytest.raises(PourfeelError, match=what):
            FrankaRobot("127.0.0.1", **kw)
    with pytest.raises(PourfeelError, match="empty"):
        FrankaRobot(" ")


def test_stale_threshold_from_the_environment(monkeypatch):
    monkeypatch.setenv("POURFEEL_FRANKA_STALE_S", "1.5")
    assert FrankaRobot("h").stale_after_s == 1.5
    monkeypatch.setenv("POURFEEL_FRANKA_STALE_S", "soon")
    with pytest.raises(PourfeelError, match="POURFEEL_FRANKA_STALE_S"):
        FrankaRobot("h")


def test_check_state_flags_any_non_finite_value():
    t, q = np.arange(3) * 1e-3, np.zeros((3, 7))
    check_state(t, q, q, q)
    tau = q.copy()
    tau[2, 5] = np.inf
    with pytest.raises(DriverFault) as ei:
        check_state(t, q, q, tau)
    assert ei.value.outcome == "robot_state_nan" and "tau_J" in str(ei.value)


# ------------------------------------------------------------------------ over the protocol
class ServedThread:
    """A served FR3 cell in a thread, with every 1 ms joint velocity recorded."""

    def __init__(self):
        from pourfeel.serve import ServedCell, ServeOptions
        from pourfeel.sim.world import load_world

        self.served = ServedCell(load_world(None, arm="fr3"), ServeOptions(realtime=1.0))
        self.dq: list[tuple] = []
        self.cmd: list[float] = []  # the wrist velocity the driver commanded, per 1 ms step
        adv = self.served.robot.advance
        jv = self.served.robot._joint_velocity_control

        def advance():
            adv()
            self.dq.append(self.served.robot._state.dq)

        def joint_velocity_control(target_dq):
            self.cmd.append(float(target_dq[6]))
            jv(target_dq)

        self.served.robot.advance = advance
        self.served.robot._joint_velocity_control = joint_velocity_control
        self.thread = threading.Thread(target=self.served.serve_forever, daemon=True)
        self.thread.start()

    def halt(self):
        self.served.request_stop()
        self.thread.join(timeout=10)

    def close(self):
        self.halt()
        self.served.stop()


@pytest.fixture(scope="module")
def served():
    if not _have_franka():
        pytest.skip("the franka extra is not installed")
    s = ServedThread()
    yield s
    s.close()


@pytest.fixture(scope="module")
def robot(served):
    r = FrankaRobot(served.served.hostname, stale_after_s=1.0)
    r.connect()
    yield r
    r.close()


@needs_franka
def test_connect_reads_the_limits_scaled_by_the_dynamics_factor(robot):
    lim = robot.limits
    assert set(lim) == {"joint_velocity_rad_s", "joint_acceleration_rad_s2", "joint_jerk_rad_s3"}
    v = np.array(lim["joint_velocity_rad_s"])
    assert v.shape == (7,) and np.all(v > 0)
    raw = np.asarray(robot._r.joint_velocity_limit.get())  # the driver's own, unscaled
    np.testing.assert_allclose(v, raw * robot.dynamics_factor)
    assert robot.dynamics_factor < 1.0
    assert robot.describe_limits()["dynamics_factor"] == robot.dynamics_factor


@needs_franka
def test_joint_motion_keeps_every_joint_below_the_requested_speed(served, robot):
    q0 = robot.joint_positions()
    q1 = q0.copy()
    q1[0] += 0.1
    served.dq.clear()
    robot.move_to_joints(q1, 0.2)
    time.sleep(0.3)  # the cell's position servos settle behind the driver's trajectory
    np.testing.assert_allclose(robot.joint_positions()[0], q1[0], atol=0.02)
    dq = np.abs(np.array(served.dq))
    assert dq[:, 0].max() > 0.05  # it moved ...
    assert dq.max() <= 0.2 * 1.1  # ... no joint faster than asked
    robot.move_to_joints(q0, 0.2)


@needs_franka
def test_wrist_velocity_stays_inside_the_scaled_limits_and_stops(served, robot):
    q0 = robot.joint_positions()
    robot.set_pour_frame(q0, served.served.cell.arm.tilt_sign)
    vmax = robot.limits["joint_velocity_rad_s"][6]
    amax = robot.limits["joint_acceleration_rad_s2"][6]
    served.dq.clear()
    served.cmd.clear()
    for _ in range(40):  # ask for twice the scaled limit
        robot.read()
        robot.command_wrist_velocity(2.0 * vmax)
        robot.tick()
    for _ in range(40):
        snap = robot.read()
        robot.command_wrist_velocity(0.0)
        robot.tick()
    dq7 = np.array(served.dq)[:, 6]
    assert np.abs(dq7).max() > 0.8 * vmax
    assert np.abs(dq7).max() <= vmax * 1.05
    # The server runs in this process's Python thread, paced by the wall clock: on a busy machine
    # it falls behind and steps several 1 ms cycles at once, the driver's reply arrives for the
    # last of them only, so a command repeats for a few steps and the next catches up (the
    # driver's limiter steps by the period the robot reports). Any window of steps can therefore
    # read above the limit (a 50 ms window read 1.13x in one CI run); the ramp as a whole, from
    # rest to its top, cannot.
    def peak_acc(v, w=50):
        return float(np.abs(v[w:] - v[:-w]).max()) / (w * 1e-3)

    cmd = np.abs(np.array(served.cmd))
    first, top = int(np.argmax(cmd > 0.0)), int(np.argmax(cmd >= 0.98 * cmd.max()))
    assert top > first + 20  # a ramp of many steps, not a jump
    ramp = cmd[top] / ((top - first + 1) * 1e-3)
    assert 0.9 * amax <= ramp <= 1.1 * amax  # the driver ramps at the scaled limit ...
    assert peak_acc(cmd) <= 2.0 * amax  # (no window near a jump: one would read ~50x the limit)
    assert peak_acc(dq7) <= amax * 1.2  # ... and the wrist follows it
    rp = served.served.cell.config.robot  # the measured velocity carries its noise and encoder step
    assert abs(dq7[-1]) < 1e-3 + 4.0 * rp.joint_velocity_noise_std_radps + rp.joint_velocity_resolution_radps
    assert abs(dq7[-10:].mean()) < 1e-3 + 2.0 * rp.joint_velocity_noise_std_radps  # at rest again
    assert snap.tilt > 0.1  # it tilted toward the receiver in the controller's frame
    assert snap.tau.shape[1] == 7 and snap.tau.shape[0] >= 5  # the 1 kHz samples of the period
    assert np.all(np.diff(snap.tau_t) > 0)
    robot.move_to_joints(q0, 0.3)


@needs_franka
def test_a_nan_in_the_served_state_is_a_robot_state_nan_fault(served, robot):
    from franky_sim.base_simulator import InnerRobotState

    cell_robot = served.served.robot
    real = cell_robot._get_state
    cell_robot._get_state = lambda: InnerRobotState(real().q, real().dq, (math.nan,) * 7)
    try:
        time.sleep(0.05)
        with pytest.raises(DriverFault) as ei:
            for _ in range(20):
                robot.read()
                robot.command_wrist_velocity(0.0)
                robot.tick()
        assert ei.value.outcome == "robot_state_nan"
    finally:
        cell_robot._get_state = real


@needs_franka
def test_a_robot_that_stops_streaming_is_stale_and_close_does_not_hang():
    s = ServedThread()
    try:
        r = FrankaRobot(s.served.hostname, stale_after_s=0.3)
        r.connect()
        r.set_pour_frame(r.joint_positions(), s.served.cell.arm.tilt_sign)
        for _ in range(5):
            r.read()
            r.command_wrist_velocity(0.05)
            r.tick()
        s.halt()  # the robot goes silent, its sockets stay open
        r.read()
        with pytest.raises(DriverFault) as ei:
            for _ in range(10):
                r.tick()
                r.read()
        assert ei.value.outcome == "robot_state_stale"
        t0 = time.monotonic()
        r.close()
        assert time.monotonic() - t0 < 10.0
    finally:
        s.close()


@needs_franka
def test_ctrl_c_mid_pour_returns_the_cup_upright_over_the_protocol():
    """A real SIGINT (Python's Ctrl-C) in the middle of the tilt: the pour ends ``interrupted``
    with the wrist returned upright by the driver's own motion, in the served world too."""
    import signal

    from pourfeel.robot.session import SessionParams, hardware_pour
    from pourfeel.sim.world import load_world

    s = ServedThread()
    cell = s.served.cell
    tilt_at_interrupt = []

    class Interrupted(FrankaRobot):
        reads = 0

        def read(self):
            snap = super().read()
            Interrupted.reads += 1
            if snap.tilt > 0.15 and not tilt_at_interrupt:  # ~9 deg into the tilt: press Ctrl-C
                tilt_at_interrupt.append(cell.tilt)
                signal.raise_signal(signal.SIGINT)
            return snap

    try:
        res = hardware_pour(Interrupted(s.served.hostname, stale_after_s=1.0), load_world(None, arm="fr3"),
                            source_ml=220.0, target_ml=120.0, speed_mlps=45.0, feedback="analytical-fz",
                            params=SessionParams(settle_s=0.2))
        assert tilt_at_interrupt and tilt_at_interrupt[0] > 0.1
        assert res.outcome == "interrupted" and res.safe_state == "upright", res.detail
        time.sleep(0.3)
        assert abs(cell.tilt) < 0.02  # the served world's cup is upright again
    finally:
        s.close()
