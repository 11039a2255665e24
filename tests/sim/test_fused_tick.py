"""The world's compiled tick and sensing (``kernels.world_tick_packed``, ``kernels.world_sense``)
and the compiled noise blocks give the Python path's numbers bit for bit; the pieces they rest on
(CPython's hypot, scipy's filter loop, the fused white-plus-coloured noise) reproduce what they
replace."""

from __future__ import annotations

import copy
import math
import sys

import numpy as np
import pytest
import scipy.signal

from pourfeel.sim import kernels, sensors
from pourfeel.sim import world as world_mod
from pourfeel.sim.world import SimCell, WorldConfig

FIELDS = ("q", "dq", "tau", "tau_t", "ft", "ft_t", "biotac", "biotac_t")


def _run(compiled: bool, tactile: bool = True, ticks: int = 700, seed: int = 4):
    cell = SimCell(WorldConfig(), source_ml=220.0, seed=seed, tactile=tactile)
    if not compiled:
        cell._tick_kernel = None
        cell._sense_kernel = None
    cell.go_to_pour_pose()
    snaps, truth = [], []
    for k in range(ticks):
        # tilt fast enough to pour (water lands on the plate) within the run, then back
        cell.command_wrist_velocity(0.6 if k < 400 else -0.4)
        snaps.append(cell.tick())
        truth.append((cell.info.tilt_true, cell.data.qpos.copy(), cell.liquid.received_volume))
    return cell, snaps, truth


@pytest.mark.parametrize("tactile", [True, False], ids=["tactile", "no-tactile"])
def test_the_compiled_tick_and_sensing_are_the_python_paths_bit_for_bit(tactile):
    fast, a, ta = _run(True, tactile)
    slow, b, tb = _run(False, tactile)
    assert fast._tick_kernel is not None and fast._sense_kernel is not None
    assert slow._tick_kernel is None and slow._sense_kernel is None
    assert fast.liquid.received_volume > 0.0  # the run poured onto the plate
    for x, y in zip(a, b, strict=True):
        assert x.t == y.t and x.tilt == y.tilt
        for f in FIELDS:
            assert np.array_equal(getattr(x, f), getattr(y, f)), f
    for (t1, q1, r1), (t2, q2, r2) in zip(ta, tb, strict=True):
        assert t1 == t2 and np.array_equal(q1, q2) and r1 == r2
    assert fast.totals_ml() == slow.totals_ml()
    assert fast.onset_tilt_true == slow.onset_tilt_true


def test_the_default_world_runs_the_compiled_paths_here():
    # what the checks against the Python path decide on this machine (CPython 3.10 / 3.11's
    # hypot, OpenBLAS's 3x3 product, numpy's rint); a fallback would be silent otherwise
    if sys.version_info[:2] not in ((3, 10), (3, 11)):
        pytest.skip("the compiled hypot reproduces CPython 3.10 / 3.11's")
    cell = SimCell(WorldConfig(), seed=0)
    assert world_mod._fused_tick_ok() and world_mod._fused_sense_ok()
    assert cell._tick_kernel is not None and cell._sense_kernel is not None


@pytest.mark.skipif(sys.version_info[:2] not in ((3, 10), (3, 11)), reason="CPython 3.10 / 3.11's hypot")
def test_the_compiled_hypot_is_cpythons():
    rng = np.random.default_rng(11)
    x = np.concatenate([[0.0, -0.0, 1.0, 3.0, 1e-310, 5e-324, 1e300], rng.standard_normal(20000)])
    y = np.concatenate([[0.0, 2.0, 0.0, 4.0, 2e-310, 5e-324, 1e300], rng.standard_normal(20000) * 1e-3])
    got = np.empty(x.shape[0])
    kernels.kernel("py_hypot_many")(x, y, got)
    assert got.tolist() == [math.hypot(a, b) for a, b in zip(x.tolist(), y.tolist(), strict=True)]


def test_the_compiled_filter_is_scipys_loop():
    rng = np.random.default_rng(2)
    b, a = scipy.signal.butter(2, 1.3, fs=1000.0)
    x = rng.standard_normal((3000, 4))
    z0 = rng.standard_normal((2, 4))
    want, zf = scipy.signal.lfilter(b, a, x, axis=0, zi=z0)
    f = sensors._block_filter(b, a)
    assert f is not None
    z, y = z0.copy(), np.empty_like(x)
    f(x, z, y)
    assert np.array_equal(y, want) and np.array_equal(z, zf)
    # and the AR(1) of the coloured noise
    x = rng.standard_normal((3000, 7))
    z0 = rng.standard_normal((1, 7))
    want, zf = scipy.signal.lfilter([1.0], [1.0, -0.99], x, axis=0, zi=z0)
    f = sensors._block_filter(np.array([1.0]), np.array([1.0, -0.99]))
    z, y = z0.copy(), np.empty_like(x)
    f(x, z, y)
    assert np.array_equal(y, want) and np.array_equal(z, zf)


def test_the_fused_noise_blocks_are_white_plus_coloured():
    scale, std, taus = np.array([0.08] * 4 + [0.03] * 3), np.array([0.01] * 4 + [0.004] * 3), (0.01, 0.1, 1.0)
    white = sensors._white(np.random.default_rng(5), scale, 500)
    colored = sensors._colored(np.random.default_rng(6), std, taus, 500)
    fused = sensors._white_colored_draw(np.random.default_rng(5), scale, np.random.default_rng(6), std, taus, 500)
    for k in range(4):  # the coloured state carries over from block to block
        assert np.array_equal(fused(500 * k), white(500 * k) + colored(500 * k))


def test_a_deep_copy_runs_on_arrays_of_its_own():
    cell = SimCell(WorldConfig(), seed=1)
    cell.go_to_pour_pose()
    cell.command_wrist_velocity(0.3)
    for _ in range(30):
        cell.tick()
    twin = copy.deepcopy(cell)
    q, mass, t = cell.data.qpos.copy(), cell.model.body_mass.copy(), cell.t
    for _ in range(30):
        twin.tick()
    assert np.array_equal(cell.data.qpos, q) and np.array_equal(cell.model.body_mass, mass) and cell.t == t
    assert not np.array_equal(twin.data.qpos, q)
