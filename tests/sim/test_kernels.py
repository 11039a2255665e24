"""The simulator's compiled kernels against numpy references, and where they are cached.

Tolerances: the F/T plate, the fingertip split, the BioTac counts, the liquid, the physics
steps and the logger's windows do the arithmetic they replaced in the same order, so they are
compared bit for bit (``tests/sim/test_gen3_unchanged.py`` hashes a whole logged trial). The
torque sensors' block sums its terms in program order where numpy's matrix products used BLAS's
order: it agrees with numpy's formula to 1e-13 N m (a few 1e-16 relative on torques of up to
~40 N m). The BioTac response is checked against a direct Gaussian formula (distances instead
of the expanded square) to 1e-12 relative.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pourfeel.data.windows import RollingMean
from pourfeel.sim import kernels
from pourfeel.sim.biotac import (
    BioTacPair,
    BioTacParams,
    FingertipGrasp,
)
from pourfeel.sim.sensors import JointTorqueSensors, TorqueSensorParams
from pourfeel.sim.world import SimCell
from tests.sim.test_biotac_geometry import (
    direct_response,  # the documented model, film law and lever included
)

ROOT = Path(__file__).resolve().parents[2]


OLD_TERMS = TorqueSensorParams(hysteresis_width_nm=(0.0, 0.0), thermal_coeff_std_nm_per_k=(0.0, 0.0),
                               colored_noise_std_nm=(0.0, 0.0), crosstalk_std=(0.0, 0.0))
"""The gain, offset, drift, ripple, friction and white noise alone (tests/sim/test_sensor_errors.py
checks the hysteresis, heating, coloured noise and cross-talk against their own references)."""


def test_torque_block_agrees_with_the_numpy_formula_to_1e_13_nm():
    rng = np.random.default_rng(3)
    s = JointTorqueSensors(OLD_TERMS, np.random.default_rng(11))
    twin = JointTorqueSensors(OLD_TERMS, np.random.default_rng(11))  # same noise stream
    for k in range(300):
        t = 0.01 * k + 1e-3 * np.arange(1, 11)
        tau = rng.normal(0.0, 15.0, size=(10, 7))
        q = rng.uniform(-3.0, 3.0, 7)
        dq = rng.uniform(-1.0, 1.0, 7)
        got = s.measure(t, tau, q, dq)
        tm = 0.5 * (t[0] + t[-1])
        noise = twin._noise.take(10)
        want = tau * twin.truth.gain + twin.drift(tm) + twin.ripple(q) + twin.friction(dq) + noise
        np.testing.assert_allclose(got, want, rtol=0.0, atol=1e-13)


def test_interpolated_torque_block_is_the_block_of_the_interpolated_torques():
    rng = np.random.default_rng(4)
    a = JointTorqueSensors(TorqueSensorParams(), np.random.default_rng(2))
    b = JointTorqueSensors(TorqueSensorParams(), np.random.default_rng(2))
    w = np.ascontiguousarray(rng.uniform(0.0, 1.0, size=(10, 6)))
    for k in range(50):
        t = 0.01 * k + 1e-3 * np.arange(1, 11)
        steps = rng.normal(0.0, 10.0, size=(6, 7))
        q, dq = rng.uniform(-3.0, 3.0, 7), rng.uniform(-1.0, 1.0, 7)
        np.testing.assert_allclose(a.measure_interpolated(t, w, steps, q, dq), b.measure(t, w @ steps, q, dq),
                                   rtol=0.0, atol=1e-13)


@pytest.mark.parametrize("wrench", [((0.0, 0.3, 4.5), (0.0, 0.05, -0.02)), ((3.0, -1.0, 2.0), (0.01, -0.1, 0.2)),
                                    ((45.0, 0.0, 4.0), (0.0, 0.0, 0.0))])
def test_biotac_response_matches_the_direct_gaussian_model(wrench):
    # the saturating readout (tests/sim/test_biotac_geometry.py checks the film law's)
    pair = BioTacPair(BioTacParams(film_law_share=0.0, shear_lever_mm=0.0), np.random.default_rng(0))
    loads = FingertipGrasp(0.04, 0.0005, 0.0).loads(*wrench)
    np.testing.assert_allclose(pair.response(loads), direct_response(pair, loads), rtol=1e-12, atol=1e-9)


def test_compiled_physics_steps_are_the_python_binding_loop_bit_for_bit():
    if kernels.mj_step_address() is None:
        pytest.skip("MuJoCo's C library not found next to the mujoco package: the binding loop is the only one")
    cells = [SimCell(source_ml=220.0, seed=2), SimCell(source_ml=220.0, seed=2)]
    cells[1]._substep_kernel = None  # the fallback: mujoco.mj_step from Python
    for c in cells:
        c.go_to_pour_pose()
        c.command_wrist_velocity(0.3)
    for _ in range(300):
        a, b = (c.tick() for c in cells)
        assert np.array_equal(a.q, b.q) and np.array_equal(a.dq, b.dq) and np.array_equal(a.tau, b.tau)
        assert np.array_equal(a.ft, b.ft) and np.array_equal(a.biotac, b.biotac)
    assert cells[0].totals_ml() == cells[1].totals_ml()


@pytest.mark.parametrize("blocks", [[100] + [10] * 40, [10] * 40, [3, 7, 10, 25, 1] * 8])
def test_window_means_are_numpys_sums_bit_for_bit(blocks):
    rng = np.random.default_rng(len(blocks))
    x = rng.normal(0.0, 5.0, size=(sum(blocks), 7))
    r = RollingMean(100, (7,))
    pos = 0
    for n in blocks:
        got = r.push_mean(x[pos:pos + n]).copy()
        pos += n
        if r._block:  # block mode: the running sum of block sums (re-summed exactly now and then)
            np.testing.assert_allclose(got, x[max(0, pos - 100):pos].mean(axis=0), rtol=0, atol=1e-12)
        else:  # ring: numpy's axis-0 sum of the ring's rows, in ring order
            want = r._buf[:r.count].sum(axis=0) / r.count
            assert np.array_equal(got, want)
            np.testing.assert_allclose(got, x[max(0, pos - 100):pos].mean(axis=0), rtol=0, atol=1e-12)


def test_kernels_are_cached_in_pourfeels_checked_folder(tmp_path):
    cache = tmp_path / "cache"
    code = ("from pourfeel.sim import kernels; kernels.kernel('grasp_split'); "
            "print(kernels.notes()['grasp_split']); print(kernels.warmup_seconds()['grasp_split'])")
    env = dict(os.environ, POURFEEL_CACHE_DIR=str(cache), PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True,
                         cwd=ROOT).stdout.splitlines()
    assert out[0] == f"cached in {cache / 'numba'}"
    assert float(out[1]) > 0.0
    saved = list((cache / "numba").rglob("*_grasp_split-*.nbi"))
    assert saved, "numba's index of the kernel is in the checked folder"
    assert (cache / "numba").stat().st_mode & 0o077 == 0


def test_a_simulating_process_does_not_import_pytorch():
    # campaign and evaluation workers pay every import once per process: torch costs ~2.4 s
    code = ("import sys; from pourfeel.data.collect import run_logged_trial; from pourfeel.sim.world import SimCell, "
            "WorldConfig; c = SimCell(WorldConfig(), source_ml=200.0, tactile=True); c.tick(); "
            "import pourfeel.estimators as e; print('torch' in sys.modules, e.KINDS[0], 'torch' in sys.modules)")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True,
                         cwd=ROOT).stdout.split()
    assert out == ["False", "proprioceptive", "False"]


def test_an_unsafe_cache_folder_means_compiled_in_memory(monkeypatch):
    import pourfeel.estimators.jit as jit

    monkeypatch.setattr(jit, "usable_cache_dir", lambda: None)
    disp, note = kernels._build("grasp_split")
    assert note.startswith("compiled in memory")
    out = np.zeros(2 * kernels.LOAD_FIELDS)
    disp(0.0, 0.0, 4.0, 0.0, 0.0, 0.0, FingertipGrasp(0.04).constants, out)
    assert out[0] == out[kernels.LOAD_FIELDS] == 20.0  # the squeeze on both fingers


def test_compiled_normal_draws_are_numpys_and_leave_the_generator_where_numpy_would():
    from pourfeel.sim import kernels

    for k, bg in enumerate((np.random.PCG64, np.random.Philox, np.random.SFC64)):
        want, got = np.random.Generator(bg(100 + k)), np.random.Generator(bg(100 + k))
        for shape in ((4000, 7), (3, 400, 7), (400, 2, 19), 5, (0, 7)):
            a, b = want.standard_normal(shape), kernels.standard_normal(got, shape)
            assert a.shape == b.shape and a.dtype == b.dtype == np.float64 and np.array_equal(a, b)
        assert np.array_equal(want.integers(0, 2**62, 16), got.integers(0, 2**62, 16))
    assert kernels._NORMALS_OK == [True]  # the compiled draw was used here


def test_normal_draws_of_a_legacy_generator_are_numpys():
    from pourfeel.sim import kernels

    a = np.random.RandomState(3).standard_normal((50, 7))
    assert np.array_equal(kernels.standard_normal(np.random.RandomState(3), (50, 7)), a)
