"""The bending moments carried through the arm's joints, for the torque gauges' cross-talk.

A joint transmits a full wrench from its parent link to its child; the gauge is meant to read
only the moment about the joint axis, and reads a small part of the other two (see
:class:`~pourfeel.sim.sensors.TorqueSensorParams`'s ``crosstalk_std``). The world computes these
moments once per control tick, only when the cross-talk is on (``mj_rnePostConstraint`` costs
~10 us after a physics step).
"""

from __future__ import annotations

from functools import lru_cache

import mujoco
import numpy as np

from pourfeel.sim import kernels


@lru_cache(maxsize=16)
def _perpendiculars(axes: bytes) -> np.ndarray:
    """Two unit vectors perpendicular to each joint axis (``axes``: the (j, 3) float64 axes'
    bytes), shape (j, 3, 2); computed once per set of axes (the array is only read)."""
    perp = np.zeros((len(axes) // 24, 3, 2))
    for r, a in enumerate(np.frombuffer(axes).reshape(-1, 3)):
        a = a / np.linalg.norm(a)
        u1 = np.cross(a, np.eye(3)[int(np.argmin(np.abs(a)))])
        u1 /= np.linalg.norm(u1)
        perp[r] = np.stack([u1, np.cross(a, u1)], axis=1)
    return np.ascontiguousarray(perp)


class JointBending:
    """The bending moments carried through each joint, once per control tick, for the torque
    gauges' cross-talk: MuJoCo's interaction force of the joint's child body with its parent
    (``cfrc_int`` after ``mj_rnePostConstraint``: the parent's wrench on the child's subtree, at the
    subtree's centre of mass), moved to the joint's anchor and projected on two axes perpendicular
    to the joint axis, fixed in the child body (where the gauge sits). (Its component along the
    axis is the joint torque itself.) Shape (7, 2) [N m]; the state is that of the last physics
    step's start, as for the torque sensors' values."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, joint_names: tuple[str, ...]):
        self.model, self.data = model, data
        jid = np.array([model.joint(n).id for n in joint_names], dtype=np.int64)
        self._jid = jid
        self._body = np.ascontiguousarray(model.jnt_bodyid[jid], dtype=np.int64)
        self._root = np.ascontiguousarray(model.body_rootid[self._body], dtype=np.int64)
        self._perp = _perpendiculars(np.ascontiguousarray(model.jnt_axis[jid]).tobytes())
        self._views = (data.cfrc_int, data.subtree_com, data.xanchor, data.xmat)
        self._out = np.zeros((len(jid), 2))
        self._kernel = kernels.kernel("bending")

    def __call__(self) -> np.ndarray:
        """The bending moments now, (7, 2) [N m] (the same array each call, overwritten)."""
        mujoco.mj_rnePostConstraint(self.model, self.data)
        self._kernel(*self._views, self._jid, self._body, self._root, self._perp, self._out)
        return self._out

    def reference(self) -> np.ndarray:
        """The same in numpy (for tests): the kernel's arithmetic written with vectors."""
        d = self.data
        mujoco.mj_rnePostConstraint(self.model, d)
        f = d.cfrc_int[self._body]
        moment = f[:, :3] + np.cross(d.subtree_com[self._root] - d.xanchor[self._jid], f[:, 3:])
        rot = d.xmat[self._body].reshape(-1, 3, 3)  # body -> world
        return np.einsum("jki,jk->ji", self._perp, np.einsum("jki,jk->ji", rot, moment))


__all__ = ["JointBending"]
