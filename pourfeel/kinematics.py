"""End-effector wrench from joint torques (the paper's "EE Forces"), and Analytical Fz.

The paper writes lambda = J^T tau (joint torques from an end-effector wrench) and inverts it with
the Moore-Penrose pseudo-inverse, wrench = J^{+T} lambda. For the 6x7 Jacobian of a 7-DOF arm (full
row rank away from singularities) J^{+T} = (J J^T)^{-1} J, so one 6x6 Cholesky solve replaces the
SVD of ``pinv``.

Sign and frame conventions (tested):

* ``tau`` [N m] are the torques the joint actuators produce (what the joint torque sensors read).
* The returned wrench (Fx, Fy, Fz [N], Tx, Ty, Tz [N m]) is the one the arm applies **to what it
  holds**, at the site's origin, in the robot base frame (z up). Holding a static payload of
  mass m at rest therefore gives Fz = +m g; the moment is about the site origin.
* The weight poured out of the held container is ``fz_baseline - fz`` (:func:`analytical_poured_weight`).

It assumes static equilibrium: arm accelerations, Coriolis and the arm's own gravity load are all
folded into the wrench; the paper removes the constant part with a baseline taken at the pour pose.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np

from pourfeel.errors import PourfeelError
from pourfeel.sim.arms import joint_names_in


class EndEffectorWrench:
    """J^{+T} tau on a nominal MuJoCo model of the arm.

    Args:
        model: the *nominal* model (the estimator's belief; never the world's true one). Any model
            with the seven joints of a registered arm (``joint_1`` .. ``joint_7`` on the Gen3,
            ``fr3_joint1`` .. ``fr3_joint7`` on the FR3) and ``site``; only its kinematics are used.
        site: the point and frame of the Jacobian (default ``end_effector``).
    """

    def __init__(self, model: mujoco.MjModel, site: str = "end_effector") -> None:
        self._model = model
        self._site_name = site
        self._data = mujoco.MjData(model)
        self._sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
        if self._sid < 0:
            names = [model.site(i).name for i in range(model.nsite)]
            raise PourfeelError(f"site {site!r} is not in the model; valid sites are {names}")
        ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in joint_names_in(model)]
        self._qadr = model.jnt_qposadr[ids].copy()
        dadr = model.jnt_dofadr[ids].copy()
        self._jac_full = np.zeros((6, model.nv))
        # mj_jacSite writes translational and rotational rows into these two views of one buffer.
        self._jacp, self._jacr = self._jac_full[:3], self._jac_full[3:]
        contiguous = np.array_equal(dadr, np.arange(dadr[0], dadr[0] + 7))
        self._cols = slice(int(dadr[0]), int(dadr[0]) + 7) if contiguous else dadr
        self._jjt = np.zeros((6, 6))
        self._rhs = np.zeros(6)
        self._out = np.zeros(6)
        # per-call work kept to the MuJoCo and numpy calls themselves: the arm's qpos entries as
        # one view where they are contiguous, the Jacobian's arm columns and its transpose as
        # views made once, and the q the kinematics last ran at (a wrench and a site height at
        # the same q share one mj_kinematics)
        qa = self._qadr
        qcontig = np.array_equal(qa, np.arange(qa[0], qa[0] + 7))
        self._qpos = self._data.qpos[int(qa[0]) : int(qa[0]) + 7] if qcontig else None
        # (a view where the arm's columns are one block, else a copy refreshed by each kinematics call)
        self._jac = self._jac_full[:, self._cols]
        self._jac_t = self._jac.T
        self._kin_q: bytes | None = None
        self._jjt_q = np.zeros((6, 6))  # J J^T at that q, Cholesky-factored, and its rank (compiled path)
        self._rank_q = 0
        self._fast = _compiled_kinematics(self)

    def __deepcopy__(self, memo: dict) -> EndEffectorWrench:
        """A fresh instance on a copy of the model: the compiled calls hold its data's addresses."""
        new = type(self)(copy.deepcopy(self._model, memo), self._site_name)
        memo[id(self)] = new
        return new

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Site Jacobian at ``q`` [rad] (7,): shape (6, 7), rows (v_x, v_y, v_z, w_x, w_y, w_z) in the
        base frame, so that (v, w) = J dq for the site origin's velocity [m/s] and the angular one."""
        self._kinematics(q)
        return self._jac_full[:, self._cols].copy()

    def _kinematics(self, q: np.ndarray) -> None:
        key = (q if type(q) is np.ndarray and q.dtype == np.float64 else np.asarray(q, dtype=np.float64)).tobytes()
        if key == self._kin_q:  # the same q, bit for bit, as the last call: its results are in place
            return
        fast = self._fast
        if fast is not None:
            self._rank_q = fast[0](*fast[1], q, self._jac_full, self._sid, fast[2], self._jjt_q)
        else:
            self._kinematics_py(q)
        if not isinstance(self._cols, slice):  # the arm's columns are a copy here, not a view
            np.take(self._jac_full, self._cols, axis=1, out=self._jac)
        self._kin_q = key

    def _kinematics_py(self, q: np.ndarray) -> None:
        d = self._data
        if self._qpos is not None:
            self._qpos[:] = q
        else:
            d.qpos[self._qadr] = q
        mujoco.mj_kinematics(self._model, d)
        mujoco.mj_comPos(self._model, d)  # mj_jac needs cdof and subtree_com
        mujoco.mj_jacSite(self._model, d, self._jacp, self._jacr, self._sid)

    def site_z(self, q: np.ndarray, site: int) -> float:
        """Height [m] in the base frame of site ``site`` (an id of this model) at joint angles
        ``q`` (7,), from the same kinematics as :meth:`wrench` (one ``mj_kinematics`` for both
        at one q)."""
        self._kinematics(q)
        return float(self._data.site_xpos[site, 2])

    def wrench(self, q: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Wrench the arm applies at the site, (Fx, Fy, Fz [N], Tx, Ty, Tz [N m]), base frame, (6,).

        Args:
            q: joint positions [rad], shape (7,).
            tau: joint torques the actuators produce [N m], shape (7,) (e.g. a 100 ms window mean).

        Raises:
            PourfeelError: the arm is at a kinematic singularity (J J^T not positive definite).
        """
        self._kinematics(q)
        jac = self._jac
        if self._fast is not None:  # J J^T, factored, comes with the kinematics at q
            np.matmul(jac, tau, out=self._rhs)
            rank, jjt = self._rank_q, self._jjt_q
        else:
            jjt = self._jjt
            np.matmul(jac, self._jac_t, out=jjt)
            np.matmul(jac, tau, out=self._rhs)
            rank = mujoco.mju_cholFactor(jjt, 1e-12)
        if rank < 6:
            raise PourfeelError(f"the arm is at a kinematic singularity at q = {np.round(q, 4).tolist()} rad; "
                                "the end-effector wrench is undefined there")
        mujoco.mju_cholSolve(self._out, jjt, self._rhs)
        return self._out.copy()

    def fz(self, q: np.ndarray, tau: np.ndarray) -> float:
        """Vertical force [N] the arm applies to what it holds (+m g for a payload of mass m)."""
        return float(self.wrench(q, tau)[2])


_AGREES: dict[str, bool] = {}
"""Whether the compiled kinematics reproduce the MuJoCo binding's Jacobian and numpy's J J^T on
this machine, bit for bit (checked once per process)."""


def _compiled_kinematics(ee: EndEffectorWrench) -> tuple | None:
    """The compiled kinematics call for ``ee`` (:func:`pourfeel.sim.kernels.ee_kinematics`:
    the three MuJoCo calls of :meth:`EndEffectorWrench._kinematics_py` and J J^T in one call),
    or None where MuJoCo's C functions cannot be found or the result would differ from the
    Python path's in any bit (checked once per process on a few joint configurations)."""
    from pourfeel.sim import kernels

    addrs = [kernels.mj_function_address(n) for n in ("mj_kinematics", "mj_comPos", "mj_jacSite", "mju_cholFactor")]
    if any(a is None for a in addrs):
        return None
    m, d = ee._model, ee._data
    fn = kernels.kernel("ee_kinematics")
    cols = (np.arange(ee._cols.start, ee._cols.stop) if isinstance(ee._cols, slice) else np.asarray(ee._cols)).astype(np.int64)
    fast = (fn, (*addrs, int(m._address), int(d._address), d.qpos, np.ascontiguousarray(ee._qadr, dtype=np.int64)), cols)
    if "ok" not in _AGREES:
        _AGREES["ok"] = _agrees(ee, fast)
    return fast if _AGREES["ok"] else None


def _agrees(ee: EndEffectorWrench, fast: tuple) -> bool:
    rng = np.random.default_rng(0)
    q0 = ee._data.qpos[ee._qadr].copy()
    jac_py, jac_fast, jjt = np.zeros_like(ee._jac_full), np.zeros_like(ee._jac_full), np.zeros((6, 6))
    try:
        for k in range(16):
            q = q0 + rng.normal(scale=0.7, size=7) if k else q0
            ee._kinematics_py(q)
            jac_py[:] = ee._jac_full
            jac = ee._jac_full[:, ee._cols]  # (ee._jac is refreshed by _kinematics, not here)
            want = np.matmul(jac, jac.T)
            rank = mujoco.mju_cholFactor(want, 1e-12)
            xpos = ee._data.site_xpos.copy()
            got = fast[0](*fast[1], q, jac_fast, ee._sid, fast[2], jjt)
            if not (np.array_equal(jac_fast, jac_py) and np.array_equal(jjt, want) and got == rank
                    and np.array_equal(ee._data.site_xpos, xpos)):
                return False
    finally:
        ee._kin_q = None
    return True


def analytical_poured_weight(fz_baseline: float | np.ndarray, fz: float | np.ndarray) -> float | np.ndarray:
    """Weight poured out of the held container [N] = Fz at the baseline minus Fz now ("Analytical Fz")."""
    return fz_baseline - fz
