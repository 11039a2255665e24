"""The logged pour's shared kinematics give the simulator's own numbers, bit for bit."""

import math

import numpy as np

from pourfeel.kinematics import EndEffectorWrench
from pourfeel.pour import _lip_height_of
from pourfeel.sim.world import SimCell


def test_lip_height_from_the_wrench_kinematics_is_the_cells():
    cell = SimCell(source_ml=200.0, seed=0, tactile=False)
    ee = EndEffectorWrench(cell.nominal)
    lip = _lip_height_of(cell, ee)
    rng = np.random.default_rng(1)
    q0 = cell.waypoints["pour"]
    for k in range(200):
        q = q0 + rng.normal(scale=0.3, size=7)
        received = float(rng.uniform(-1.0, 3.0))
        tau = rng.normal(size=7)
        if k % 2:  # the wrench first, then the height at the same q (it reuses the kinematics)
            w = ee.wrench(q, tau)
            h = lip(q, received)
        else:
            h = lip(q, received)
            w = ee.wrench(q, tau)
        assert h == cell.lip_height_above_receiver(q, received)
        assert np.array_equal(w, EndEffectorWrench(cell.nominal).wrench(q, tau))


def test_the_wrench_recomputes_at_a_new_q_and_for_nan():
    cell = SimCell(source_ml=200.0, seed=0, tactile=False)
    ee, fresh = EndEffectorWrench(cell.nominal), EndEffectorWrench(cell.nominal)
    q = cell.waypoints["pour"].copy()
    tau = np.linspace(-1.0, 1.0, 7)
    a = ee.wrench(q, tau)
    q[6] += 1e-3  # the same array, changed in place
    b = ee.wrench(q, tau)
    assert not np.array_equal(a, b) and np.array_equal(b, fresh.wrench(q, tau))
    q[0] = math.nan
    assert np.isnan(ee.site_z(q, cell.nominal.site("lip").id))


def test_compiled_kinematics_give_the_binding_path_wrench_bit_for_bit():
    import pytest

    from pourfeel.errors import PourfeelError

    cell = SimCell(source_ml=200.0, seed=0, tactile=False)
    fast, plain = EndEffectorWrench(cell.nominal), EndEffectorWrench(cell.nominal)
    assert fast._fast is not None  # MuJoCo's C functions were found and agree on this machine
    plain._fast = None
    rng = np.random.default_rng(7)
    for _ in range(300):
        q = cell.waypoints["pour"] + rng.normal(scale=1.0, size=7)
        tau = rng.normal(scale=10.0, size=7)
        assert np.array_equal(fast.wrench(q, tau), plain.wrench(q, tau))
        assert np.array_equal(fast.jacobian(q), plain.jacobian(q))
    q = np.zeros(7)  # the arm stretched straight up: joints 1, 3, 5, 7 share one axis
    with pytest.raises(PourfeelError, match="singularity") as want:
        plain.wrench(q, np.ones(7))
    with pytest.raises(PourfeelError, match="singularity") as got:
        fast.wrench(q, np.ones(7))
    assert str(got.value) == str(want.value)
