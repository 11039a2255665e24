"""The logger's fused tick (one compiled call per row) logs what its general path logs, bit for bit."""

import numpy as np

from pourfeel.data import logger as logger_mod
from pourfeel.data.logger import PourLogger
from pourfeel.pour import closed_loop_pour


def _same(a, b, columns=None):
    """Column by column, bit for bit, NaN where NaN (a table's equals() counts NaN as different)."""
    columns = columns or a.column_names
    assert a.column_names == b.column_names and a.num_rows == b.num_rows
    for c in columns:
        x, y = a[c].to_numpy(zero_copy_only=False), b[c].to_numpy(zero_copy_only=False)
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), c


def _pour():
    return closed_loop_pour(source_ml=150.0, target_ml=40.0, speed_mlps=15.0, feedback="ft", seed=3, log=True)


def test_fused_and_general_ticks_log_the_same_table(monkeypatch):
    used = []
    fused = PourLogger._fused_tick

    def spy(self, *a):
        ok = fused(self, *a)
        used.append(ok)
        return ok

    monkeypatch.setattr(PourLogger, "_fused_tick", spy)
    a = _pour()
    assert sum(used) > 0.9 * a.table.num_rows  # nearly every row came from the fused tick
    monkeypatch.setattr(PourLogger, "_fused_tick", lambda self, *a: False)
    b = _pour()
    _same(a.table, b.table)
    assert a.table.schema.metadata == b.table.schema.metadata
    assert a.to_json() | {"wall_time_s": 0} == b.to_json() | {"wall_time_s": 0}


def test_a_block_of_another_type_takes_the_general_path():
    # float32 torques are not a compiled signature: the general path converts them
    from pourfeel.robot.base import SensorSnapshot

    def snap(t, k, dtype):
        rng = np.random.default_rng(k)
        return SensorSnapshot(t=t, q=rng.normal(size=7), dq=rng.normal(size=7),
                              tau=rng.normal(size=(10, 7)).astype(dtype), tau_t=np.full(10, t),
                              ft=rng.normal(size=(2, 6)), ft_t=np.full(2, t),
                              biotac=rng.integers(0, 4000, size=(1, 2, 19)).astype(np.int16),
                              biotac_t=np.array([t]), tilt=0.1)

    def run(dtype):
        lg = PourLogger(lambda q, tau: np.concatenate([tau[:3], q[:3]]))
        for k in range(400):
            t = 0.01 * (k + 1)
            if k == 20:
                lg.begin_baseline()
            lg.tick(snap(t, k, dtype), {"lip_height_m": 0.1, "state": 1})
        return lg.to_table()

    a, b = run(np.float64), run(np.float32)
    assert a.num_rows > 200
    cols = [c for c in a.column_names if c not in logger_mod.schema.TORQUES and c not in logger_mod.schema.EE_WRENCH]
    _same(a, b, cols)


def _needs_numpy_blas():
    import pytest

    from pourfeel.sim import kernels

    if kernels.blas_dgemv_address() is None:
        pytest.skip("numpy here is not built on its own OpenBLAS (scipy_cblas_dgemv64_): the compiled wrench is off")


def test_the_compiled_wrench_and_lip_log_what_the_python_kinematics_log(monkeypatch):
    _needs_numpy_blas()
    # the logged pour's wrench, lip height and row in one compiled call (kernels.log_tick_ee)
    # against the same tick with the wrench and the lip from EndEffectorWrench's Python calls
    tables = {}
    calls = []
    real = logger_mod._ee_table

    def spy(lip):
        EE = real(lip)
        calls.append(EE is not None)
        return EE

    monkeypatch.setattr(logger_mod, "_ee_table", spy)
    tables["compiled"] = _pour()
    assert calls == [True]  # numpy's BLAS was found and the compiled wrench agreed with it
    monkeypatch.setattr(logger_mod, "_ee_table", lambda lip: None)
    tables["python"] = _pour()
    a, b = tables["compiled"], tables["python"]
    _same(a.table, b.table)
    assert a.to_json() | {"wall_time_s": 0} == b.to_json() | {"wall_time_s": 0}


def _cell_lip():
    from pourfeel.kinematics import EndEffectorWrench
    from pourfeel.pour import _lip_height_of
    from pourfeel.sim.world import SimCell

    cell = SimCell(source_ml=200.0, seed=0, tactile=False)
    return cell, _lip_height_of(cell, EndEffectorWrench(cell.nominal))


def test_the_compiled_wrench_kernel_is_the_python_wrench_bit_for_bit():
    _needs_numpy_blas()
    from pourfeel.sim import kernels

    cell, lip = _cell_lip()
    EE = logger_mod._ee_table(lip)
    assert EE is not None
    fn = kernels.kernel("ee_wrench")
    rng = np.random.default_rng(11)
    got = np.zeros(7)
    for _ in range(300):
        q = cell.waypoints["pour"] + rng.normal(scale=1.0, size=7)
        tau = rng.normal(scale=30.0, size=7)
        received = float(rng.uniform(-2.0, 4.0))
        assert fn(EE, q, tau, received, got) == 6
        lip.ee._kin_q = None
        assert got[6] == cell.lip_height_above_receiver(q, received)
        assert np.array_equal(got[:6], lip.ee.wrench(q, tau))


def test_a_logger_with_a_lip_logs_the_height_from_the_received_weight():
    # the column is computed from TickExtras.received_n (lip_height_m is not read) and is the cell's
    from pourfeel.robot.base import SensorSnapshot

    cell, lip = _cell_lip()
    rng = np.random.default_rng(5)
    q0 = cell.waypoints["pour"]
    lg = PourLogger(lip.ee.wrench, lip=lip)
    want = []
    for k in range(400):
        t = 0.01 * (k + 1)
        if k == 20:
            lg.begin_baseline()
        q = q0 + rng.normal(scale=1e-3, size=7)
        received = float(rng.uniform(0.0, 2.0))
        snap = SensorSnapshot(t=t, q=q, dq=rng.normal(size=7), tau=rng.normal(size=(10, 7)), tau_t=np.full(10, t),
                              ft=rng.normal(size=(2, 6)), ft_t=np.full(2, t),
                              biotac=rng.integers(0, 4000, size=(1, 2, 19)).astype(np.int16),
                              biotac_t=np.array([t]), tilt=0.1)
        n = lg.rows
        lg.tick(snap, {"lip_height_m": 123.0, "received_n": received})
        if lg.rows > n:
            want.append(cell.lip_height_above_receiver(q, received))
    assert lg.rows > 200
    got = lg.to_table()[logger_mod.schema.LIP_HEIGHT].to_numpy()
    assert np.array_equal(got, np.asarray(want, dtype=got.dtype))


def test_a_singular_arm_raises_from_the_compiled_tick_as_from_the_wrench():
    _needs_numpy_blas()
    import pytest

    from pourfeel.errors import PourfeelError
    from pourfeel.robot.base import SensorSnapshot

    cell, lip = _cell_lip()
    lg = PourLogger(lip.ee.wrench, lip=lip)

    def snap(t, q):
        return SensorSnapshot(t=t, q=q, dq=np.zeros(7), tau=np.ones((10, 7)), tau_t=np.full(10, t),
                              ft=np.zeros((2, 6)), ft_t=np.full(2, t), biotac=np.zeros((1, 2, 19), dtype=np.int16),
                              biotac_t=np.array([t]), tilt=0.0)

    k = 0
    for k in range(150):
        if k == 20:
            lg.begin_baseline()
        lg.tick(snap(0.01 * (k + 1), cell.waypoints["pour"].copy()), {"received_n": 0.0})
    rows = lg.rows
    assert rows > 0 and lg._EE is not None
    with pytest.raises(PourfeelError, match="singularity"):
        lg.tick(snap(0.01 * (k + 2), np.zeros(7)), {"received_n": 0.0})
    assert lg.rows == rows  # the row was not counted


def test_a_copied_logger_with_a_lip_logs_on_its_own_kinematics():
    # a deep copy mid-trial logs the same rows as the original from there on, and ticking the copy
    # leaves the original's kinematics alone
    import copy

    from pourfeel.robot.base import SensorSnapshot

    cell, lip = _cell_lip()
    rng = np.random.default_rng(2)
    snaps = []
    for k in range(300):
        t = 0.01 * (k + 1)
        snaps.append((SensorSnapshot(t=t, q=cell.waypoints["pour"] + rng.normal(scale=1e-3, size=7),
                                     dq=rng.normal(size=7), tau=rng.normal(size=(10, 7)), tau_t=np.full(10, t),
                                     ft=rng.normal(size=(2, 6)), ft_t=np.full(2, t),
                                     biotac=rng.integers(0, 4000, size=(1, 2, 19)).astype(np.int16),
                                     biotac_t=np.array([t]), tilt=0.1), {"received_n": float(rng.uniform(0, 2))}))
    lg = PourLogger(lip.ee.wrench, lip=lip)
    for k, (s, ex) in enumerate(snaps[:250]):
        if k == 20:
            lg.begin_baseline()
        lg.tick(s, ex)
    twin = copy.deepcopy(lg)
    assert twin._lip.ee is not lip.ee and twin._lip.ee._data is not lip.ee._data
    for s, ex in snaps[250:]:
        twin.tick(s, ex)
    for s, ex in snaps[250:]:
        lg.tick(s, ex)
    _same(lg.to_table(), twin.to_table())
