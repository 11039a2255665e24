"""End-effector wrench from joint torques: payload recovery, sign and frame, Jacobian, end to end."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from pourfeel.errors import PourfeelError
from pourfeel.kinematics import EndEffectorWrench, analytical_poured_weight
from pourfeel.sim.arm import (
    END_EFFECTOR_POS,
    END_EFFECTOR_RPY,
    FF_ACTUATORS,
    POSITION_LIMITS,
    SERVO_ACTUATORS,
    build_arm_mjcf,
    fmt,
    rpy_to_quat,
)
from pourfeel.sim.ik import pour_pose
from pourfeel.sim.scene import CellParams, build_cell_mjcf

PAYLOAD_MASS = 0.4
PAYLOAD_COM = np.array([0.012, -0.02, 0.09])  # in the end_effector frame [m]


def _payload_model() -> mujoco.MjModel:
    """The bare arm with a rigid payload welded at the end_effector site."""
    root = ET.fromstring(build_arm_mjcf())
    bracelet = next(b for b in root.iter("body") if b.get("name") == "bracelet_link")
    body = ET.SubElement(bracelet, "body", name="payload", pos=fmt(END_EFFECTOR_POS),
                         quat=fmt(rpy_to_quat(END_EFFECTOR_RPY)))
    ET.SubElement(body, "inertial", pos=fmt(PAYLOAD_COM), mass=repr(PAYLOAD_MASS), diaginertia="1e-4 2e-4 3e-4")
    return mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))


@pytest.fixture(scope="module")
def payload() -> tuple[mujoco.MjModel, mujoco.MjData, EndEffectorWrench]:
    m = _payload_model()
    return m, mujoco.MjData(m), EndEffectorWrench(m)


def _gravity_torque(m: mujoco.MjModel, d: mujoco.MjData, q: np.ndarray) -> np.ndarray:
    d.qpos[:] = q
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    return d.qfrc_bias.copy()  # at rest: the torques that hold the arm against gravity


def _payload_torque(m, d, q) -> tuple[np.ndarray, np.ndarray]:
    """(torques due to the payload alone [N m], payload COM relative to the site [m] in the base frame)."""
    bid = m.body("payload").id
    m.body_mass[bid] = PAYLOAD_MASS
    with_payload = _gravity_torque(m, d, q)
    r = d.xipos[bid] - d.site("end_effector").xpos
    m.body_mass[bid] = 0.0
    without = _gravity_torque(m, d, q)
    m.body_mass[bid] = PAYLOAD_MASS
    return with_payload - without, r


def _random_poses(rng: np.random.Generator, w: EndEffectorWrench, n: int) -> list[np.ndarray]:
    lim = np.where(np.isfinite(POSITION_LIMITS), POSITION_LIMITS, [[-np.pi, np.pi]])
    out = []
    while len(out) < n:
        q = rng.uniform(lim[:, 0], lim[:, 1])
        if np.linalg.cond(w.jacobian(q)) < 200:  # stay clear of singularities
            out.append(q)
    return out


def test_static_payload_recovered_at_random_poses(payload):
    m, d, w = payload
    rng = np.random.default_rng(0)
    weight = PAYLOAD_MASS * m.opt.gravity[2] * -1
    for q in _random_poses(rng, w, 30):
        tau, r = _payload_torque(m, d, q)
        expected = np.concatenate([[0.0, 0.0, weight], np.cross(r, [0.0, 0.0, weight])])
        wrench = w.wrench(q, tau)
        assert np.allclose(wrench, expected, rtol=0, atol=1e-6 * weight)
        assert w.fz(q, tau) == pytest.approx(weight, rel=1e-6)


def test_payload_within_noise(payload):
    m, d, w = payload
    rng = np.random.default_rng(1)
    sigma = 0.02  # N m per joint
    weight = PAYLOAD_MASS * 9.81
    for q in _random_poses(rng, w, 10):
        tau, _ = _payload_torque(m, d, q)
        jac = w.jacobian(q)
        gain = np.linalg.solve(jac @ jac.T, jac)[2]  # Fz row of J^{+T}
        sigma_fz = sigma * np.linalg.norm(gain)
        noisy = tau + sigma * rng.standard_normal((400, 7))
        fz = np.array([w.fz(q, t) for t in noisy])
        assert abs(fz.mean() - weight) < 4 * sigma_fz / np.sqrt(len(fz))
        assert fz.std() == pytest.approx(sigma_fz, rel=0.15)
        assert np.all(np.abs(fz - weight) < 5 * sigma_fz)


def test_sign_and_frame_of_a_known_force(payload):
    m, d, w = payload
    q = np.array([0.2, 0.7, -0.3, 1.5, 0.4, 1.0, 0.3])
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    jac = w.jacobian(q)
    # the arm pushing along +x / a moment about +z with the torques J^T f gives +Fx / +Tz
    for axis in range(6):
        f = np.zeros(6)
        f[axis] = 3.0
        assert np.allclose(w.wrench(q, jac.T @ f), f, atol=1e-9)
    # independent of our Jacobian: the environment pushes the held body with -5 N along x at
    # the site; holding still takes tau = -J^T f_ext, and the arm applies +5 N along x.
    site = d.site("end_effector").xpos.copy()
    qfrc = np.zeros(m.nv)
    mujoco.mj_applyFT(m, d, np.array([-5.0, 0.0, 0.0]), np.zeros(3), site, m.body("payload").id, qfrc)
    assert np.allclose(w.wrench(q, -qfrc), [5.0, 0, 0, 0, 0, 0], atol=1e-9)
    qfrc[:] = 0
    mujoco.mj_applyFT(m, d, np.zeros(3), np.array([0.0, 0.0, 0.7]), site, m.body("payload").id, qfrc)
    assert np.allclose(w.wrench(q, -qfrc), [0, 0, 0, 0, 0, -0.7], atol=1e-9)


def test_jacobian_matches_finite_differences(payload):
    m, _, w = payload
    d = mujoco.MjData(m)
    sid = m.site("end_effector").id
    rng = np.random.default_rng(2)
    h = 1e-6
    for q in _random_poses(rng, w, 5):
        jac = w.jacobian(q)
        for i in range(7):
            dq = np.zeros(7)
            dq[i] = h
            d.qpos[:] = q + dq
            mujoco.mj_kinematics(m, d)
            p_plus, r_plus = d.site_xpos[sid].copy(), d.site_xmat[sid].reshape(3, 3).copy()
            d.qpos[:] = q - dq
            mujoco.mj_kinematics(m, d)
            p_minus, r_minus = d.site_xpos[sid].copy(), d.site_xmat[sid].reshape(3, 3).copy()
            quat, omega = np.zeros(4), np.zeros(3)
            mujoco.mju_mat2Quat(quat, (r_plus @ r_minus.T).ravel())
            mujoco.mju_quat2Vel(omega, quat, 2 * h)
            assert np.allclose(jac[:3, i], (p_plus - p_minus) / (2 * h), atol=1e-7)
            assert np.allclose(jac[3:, i], omega, atol=1e-7)


def test_matches_pseudo_inverse(payload):
    _, _, w = payload
    rng = np.random.default_rng(4)
    for q in _random_poses(rng, w, 5):
        tau = rng.normal(size=7)
        assert np.allclose(w.wrench(q, tau), np.linalg.pinv(w.jacobian(q).T) @ tau, atol=1e-9)


def test_poured_liquid_seen_through_servo_torque_sensors():
    """End to end in the cell: the liquid's weight change shows in the tau sensors' Fz."""
    cell = CellParams()
    m = mujoco.MjModel.from_xml_string(build_cell_mjcf(cell))
    d = mujoco.MjData(m)
    w = EndEffectorWrench(mujoco.MjModel.from_xml_string(build_cell_mjcf(cell)))
    q = pour_pose(cell)
    lid = m.body("liquid").id

    def settle(mass: float, feed_forward: bool) -> float:
        m.body_mass[lid] = mass
        m.body_ipos[lid] = [0.0, 0.0, 0.03]
        m.body_inertia[lid] = [1e-4, 1e-4, 1e-4]
        d.qpos[:], d.qvel[:] = q, 0.0
        d.ctrl[SERVO_ACTUATORS], d.ctrl[FF_ACTUATORS] = q, 0.0
        if feed_forward:
            mujoco.mj_forward(m, d)
            d.ctrl[FF_ACTUATORS] = d.qfrc_bias
        mujoco.mj_step(m, d, nstep=2000)
        assert np.max(np.abs(d.qvel)) < 1e-6
        return w.fz(d.qpos, d.sensordata)

    poured = 0.30 * 9.81
    exact = analytical_poured_weight(settle(0.35, True), settle(0.05, True))
    assert exact == pytest.approx(poured, rel=1e-6)
    sagging = analytical_poured_weight(settle(0.35, False), settle(0.05, False))
    assert sagging == pytest.approx(poured, rel=0.01)  # servo sag moves the arm a little


def test_analytical_poured_weight_and_bad_site():
    assert analytical_poured_weight(3.0, 1.0) == 2.0
    assert np.allclose(analytical_poured_weight(np.array([3.0, 3.0]), np.array([3.0, 2.5])), [0.0, 0.5])
    with pytest.raises(PourfeelError, match="valid sites"):
        EndEffectorWrench(_payload_model(), site="wrist")


def _chain_with_a_joint_between_the_arms(extra_after: int = 3) -> mujoco.MjModel:
    """Seven hinges named as the Gen3's, with an eighth joint inside the chain: the arm's degrees
    of freedom are then not one block of the model's."""
    bodies, close = "", ""
    for i in range(1, 8):
        extra = '<joint name="extra" type="hinge" axis="1 0 0"/>' if i == extra_after + 1 else ""
        axis = ("1 0 0", "0 1 0", "0 0 1")[i % 3]
        bodies += (f'<body name="b{i}" pos="0.03 0 0.1"><joint name="joint_{i}" type="hinge" axis="{axis}"/>{extra}'
                   '<geom type="capsule" size="0.02" fromto="0 0 0 0 0 0.1" mass="0.5"/>')
        close += "</body>"
    return mujoco.MjModel.from_xml_string(
        f'<mujoco><worldbody>{bodies}<site name="end_effector" pos="0.01 0.02 0.1"/>{close}</worldbody></mujoco>')


def test_an_arm_whose_joints_are_not_one_block_gets_the_pseudo_inverse_wrench():
    m = _chain_with_a_joint_between_the_arms()
    fast, plain = EndEffectorWrench(m), EndEffectorWrench(m)
    plain._fast = None
    assert not isinstance(fast._cols, slice)
    rng = np.random.default_rng(4)
    for _ in range(50):
        q, tau = rng.normal(scale=0.6, size=7), rng.normal(scale=5.0, size=7)
        want = np.linalg.pinv(fast.jacobian(q).T) @ tau
        for ee in (fast, plain):
            np.testing.assert_allclose(ee.wrench(q, tau), want, rtol=1e-9, atol=1e-9)
