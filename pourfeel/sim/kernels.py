"""The simulator's per-tick arithmetic compiled with numba (MuJoCo stays the rigid-body engine).

Each kernel replaces a run of small numpy calls on 7-, 19- or 38-vectors whose cost was
Python's, not the arithmetic's (``benchmarks/bench_sim.py`` measures both):

* :func:`substeps`: a control tick's physics steps (the wrist target's ramp, MuJoCo's C
  ``mj_step`` called directly, the torque sensors' values after each step);
  :func:`substeps_profile` the same with the wrist velocity of each step given (a jittered command);
* :func:`torque_block`: the seven joint torque sensors' 10 ms block (interpolation of the
  physics steps' torques to 1 kHz, gain, ripple, friction, drift, noise, and where switched on
  hysteresis, motor heating and bending cross-talk); :func:`torque_extra` the last three alone;
  :func:`bending` the bending moments at the joints that the cross-talk reads;
* :func:`plate_block`: the F/T plate's internal low-pass over one block and its 200 Hz output;
* :func:`grasp_split` and :func:`held_wrench_split`: the wrench on the held cup and its split
  over the two fingertips (plain float arithmetic, the same operations in the same order as
  the Python it replaced: bit for bit);
* :func:`electrodes`: the 38 BioTac electrodes of one 100 Hz sample (skin compression
  (:func:`compression`), creep, saturation or the fluid-film law, counts);
* :func:`window_push`, :func:`ring_push` and :func:`log_row`: the 100 Hz logger's window means
  and its row; :func:`log_tick`: a logging tick's two ring pushes and its row in one call;
* :func:`ee_kinematics`: the nominal arm's kinematics, Jacobian and factored J J^T for the
  end-effector wrench (MuJoCo's C functions called directly, like ``mj_step`` above);
* :func:`world_tick` (:func:`world_tick_packed`) and :func:`world_sense`: a whole control tick of
  ``SimCell`` in two calls, the first the servo, the physics steps, the liquid and its load on
  the cup, the second every sensor's block and the measured joint state, each composed of the
  kernels above (compiled into it) plus the few lines of Python arithmetic between them, written
  with the same operations (CPython's own ``math.hypot``: :func:`py_hypot`); their fixed arrays
  arrive as one table of addresses and shapes, since numba converts each array argument on
  every call (~0.07 us each); :func:`log_tick_packed` the same for :func:`log_tick`;
* :func:`noise_block` and :func:`lfilter`: the torque sensors' white plus coloured noise and the
  F/T plate's low-pass over a block of pre-drawn normals, scipy's filter loop in scipy's order;
  :func:`normals`: the sensors' blocks of normal draws themselves, by numba's ``Generator``
  (numpy's ziggurat on the same bit generator, ~3x faster than numpy's own loop here; checked
  once per process: :func:`standard_normal`);
* :func:`log_tick_ee` (:func:`ee_wrench` for its check): a logging tick with the nominal arm's
  kinematics, the lip height and the ``J^{+T}`` wrench in the same call, ``J tau`` through the
  ``cblas_dgemv`` that numpy's matmul itself calls (:func:`blas_dgemv_address`).

The sensor classes keep their state in preallocated arrays and pass them in; the kernels write
into them. ``exp``/``tanh``/``sin`` come from the C library here and from numpy's own vector
code before, and sums run in program order instead of BLAS's: readings agree with the numpy
arithmetic to a few 1e-16 relative (``tests/sim/test_kernels.py`` states the tolerances).

The machine code is kept in numba's on-disk cache (the equivalent of ``cache=True``, pinned to
pourfeel's checked private folder, the one the training kernel uses:
:func:`pourfeel.estimators.jit.usable_cache_dir`); where that folder is not safe the kernels are
compiled in memory for the run, after one warning. Compilation happens on first use of each
kernel, not at import; :func:`warmup_seconds` says what it cost in this process.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numba
import numpy as np
from llvmlite import ir
from numba import types as nt
from numba.core import cgutils
from numba.extending import intrinsic

_f8, _i8, _i2 = nt.float64, nt.int64, nt.int16
_A1 = _f8[::1]
_A2 = _f8[:, ::1]


@intrinsic
def _fma(typingctx: Any, a: Any, b: Any, c: Any) -> Any:
    """``a * b + c`` rounded once (a fused multiply-add)."""
    sig = nt.float64(nt.float64, nt.float64, nt.float64)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        d = ir.DoubleType()
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(d, [d, d, d]), "llvm.fma.f64")
        return builder.call(fn, args)

    return sig, codegen


@intrinsic
def _call_mj(typingctx: Any, fn: Any, model: Any, data: Any) -> Any:
    """Call the C function at address ``fn`` as ``void fn(void *model, void *data)``."""
    if not all(isinstance(x, nt.Integer) for x in (fn, model, data)):
        return None

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        vp = ir.IntType(8).as_pointer()
        f = builder.inttoptr(args[0], ir.FunctionType(ir.VoidType(), [vp, vp]).as_pointer())
        builder.call(f, [builder.inttoptr(args[1], vp), builder.inttoptr(args[2], vp)])
        return context.get_dummy_value()

    return nt.void(fn, model, data), codegen


def state_property(vector: str, i: int, doc: str) -> property:
    """A float property over element ``i`` of the object's state vector attribute ``vector``
    (the array a compiled kernel reads and writes in place)."""

    def get(self: Any) -> float:
        return float(getattr(self, vector)[i])

    def set_(self: Any, value: float) -> None:
        getattr(self, vector)[i] = value

    return property(get, set_, doc=doc)


def address_table(arrays: Sequence[np.ndarray], tail: Sequence[int] = ()) -> np.ndarray:
    """Address and shape (4 int64 each: address, then up to three extents) of each array, then
    ``tail``: how the fused kernels read arrays that never change (one argument to convert per
    call instead of one per array; numba converts each array argument on every call). Each array
    must be C-contiguous float64 or int64 and stay alive and in place while the table is used;
    ValueError otherwise."""
    PT = np.zeros(4 * len(arrays) + len(tail), dtype=np.int64)
    for k, a in enumerate(arrays):
        if not (a.flags.c_contiguous and a.dtype in (np.float64, np.int64) and 1 <= a.ndim <= 3):
            raise ValueError(f"array {k} of the address table: {a.dtype} {a.shape} C={a.flags.c_contiguous}")
        PT[4 * k] = a.ctypes.data
        PT[4 * k + 1:4 * k + 1 + a.ndim] = a.shape
    PT[4 * len(arrays):] = tail
    return PT


# ------------------------------------------------------------------------------ MuJoCo sub-steps


def _substeps(mj_step: int, model: int, data: int, ctrl: np.ndarray, sens: np.ndarray, tau_adr: np.ndarray,
              sub: np.ndarray, wrist: int, w0: float, dw: float, h: float, q7: float, kvkp: float) -> float:
    """The physics steps of one control tick (``SimCell._physics_tick``): the wrist's position
    target ramps with the velocity ``w0 + dw k`` and leads by the servo damping's lag; after
    each step the seven joint torque sensors go to row ``k`` of ``sub``. ``mj_step``: the
    address of MuJoCo's C ``mj_step``; ``model``, ``data``: the structs' addresses. Returns the
    wrist target after the tick.
    """
    n = sub.shape[0] - 1
    for k in range(1, n + 1):
        wk = w0 + dw * k
        q7 += wk * h
        ctrl[wrist] = q7 + kvkp * wk
        _call_mj(mj_step, model, data)
        for j in range(tau_adr.shape[0]):
            sub[k, j] = sens[tau_adr[j]]
    return q7


def _substeps_profile(mj_step: int, model: int, data: int, ctrl: np.ndarray, sens: np.ndarray, tau_adr: np.ndarray,
                      sub: np.ndarray, wrist: int, w: np.ndarray, h: float, q7: float, kvkp: float) -> float:
    """As :func:`substeps`, with the wrist velocity of each step given (``w``, one per step:
    the ramp a jittered command makes, ``pourfeel.sim.world.jittered_ramp``)."""
    n = sub.shape[0] - 1
    for k in range(1, n + 1):
        wk = w[k - 1]
        q7 += wk * h
        ctrl[wrist] = q7 + kvkp * wk
        _call_mj(mj_step, model, data)
        for j in range(tau_adr.shape[0]):
            sub[k, j] = sens[tau_adr[j]]
    return q7


_C_FN: dict[tuple[str, str], int | None] = {}


def _c_function(package: str, symbol: str) -> int | None:
    """Address of the C function ``symbol`` in the shared library that the installed ``package``
    ships and has loaded (``mujoco``: its ``libmujoco``; ``numpy``: the OpenBLAS of its wheel),
    or None where no such library or symbol is found. Looked up once per process."""
    key = (package, symbol)
    if key not in _C_FN:
        import ctypes
        import glob
        import importlib
        import os

        here = os.path.dirname(importlib.import_module(package).__file__)
        patterns = {"mujoco": (os.path.join(here, "libmujoco.so*"), os.path.join(here, "libmujoco*.dylib")),
                    "numpy": (here + ".libs/*openblas64_*", os.path.join(here, ".dylibs", "*openblas64_*"))}[package]
        addr = None
        for path in sorted(p for pattern in patterns for p in glob.glob(pattern)):
            try:
                addr = ctypes.cast(getattr(ctypes.CDLL(path), symbol), ctypes.c_void_p).value
                break
            except (OSError, AttributeError):
                continue
        _C_FN[key] = addr
    return _C_FN[key]


def mj_step_address() -> int | None:
    """Address of the C ``mj_step`` of the MuJoCo library the ``mujoco`` package loaded, or None
    where it cannot be found (the world then steps through the Python binding)."""
    return _c_function("mujoco", "mj_step")


# ------------------------------------------------------------------------ joint torque sensors


TORQUE_EXTRA = 10
"""Columns of the per-joint constants of the state-dependent torque-sensor errors (``E``): the four
play operators' half-widths, the hysteresis weight, the heating's per-sample decay, (1 - decay) x
its rise per squared torque, the thermal coefficient, the two cross-talk fractions."""
TORQUE_STATE = 6
"""Columns of their per-joint state (``Z``): the four play operators' outputs, the motor heating
[K], and 1.0 once the play operators are started."""
TORQUE_HYSTERESIS, TORQUE_HEATING, TORQUE_CROSSTALK = 1, 2, 4
"""Bits of ``flags``: which of them are on."""


def _torque_extra_sample(x: float, E: np.ndarray, Z: np.ndarray, j: int, flags: int) -> float:
    """Hysteresis and motor heating of joint ``j`` for one sample of true torque ``x`` (state
    ``Z[j]`` advanced in place); returns what they add to the reading."""
    e = 0.0
    if flags & 1:
        if Z[j, 5] == 0.0:  # the play operators start centred on the first sample
            for k in range(4):
                Z[j, k] = x
            Z[j, 5] = 1.0
        h = 0.0
        for k in range(4):
            y = Z[j, k]
            lo = x - E[j, k]
            hi = x + E[j, k]
            if y < lo:
                y = lo
            elif y > hi:
                y = hi
            Z[j, k] = y
            h += y - x
        e += E[j, 4] * h
    if flags & 2:
        th = E[j, 5] * Z[j, 4] + E[j, 6] * (x * x)
        Z[j, 4] = th
        e += E[j, 7] * th
    return e


def _torque_block(W: np.ndarray, T: np.ndarray, P: np.ndarray, kr: np.ndarray, q: np.ndarray,
                  dq: np.ndarray, knots: np.ndarray, i: int, f: float, noise: np.ndarray, pos: int,
                  out: np.ndarray, E: np.ndarray, Z: np.ndarray, bend: np.ndarray, flags: int) -> None:
    """``out = (W @ T) * gain + ripple(q) + friction(dq) + drift + noise[pos:pos + n]`` (+ the
    state-dependent errors that ``flags`` switches on, see :func:`torque_extra`).

    ``W`` (n, k) @ ``T`` (k, 7) is the block's true torque (the world's interpolation of its
    physics steps; an identity ``W`` passes ``T`` through exactly). ``P`` (7, 9) per joint:
    gain, the three ripple amplitudes and phases, Coulomb and viscous friction; ``kr`` (4,): the
    three ripple harmonics and 1 / v_s. Drift: knots ``i``, ``i + 1`` at fraction ``f``. ``E``
    (7, TORQUE_EXTRA), ``Z`` (7, TORQUE_STATE), ``bend`` (7, 2) held for the block.
    """
    n = out.shape[0]
    k = W.shape[1]
    for j in range(7):
        qj = q[j]
        dqj = dq[j]
        r = (P[j, 1] * math.sin(kr[0] * qj + P[j, 4]) + P[j, 2] * math.sin(kr[1] * qj + P[j, 5])
             + P[j, 3] * math.sin(kr[2] * qj + P[j, 6]))
        r += P[j, 7] * math.tanh(dqj * kr[3]) + P[j, 8] * dqj
        r += knots[i, j] + f * (knots[i + 1, j] - knots[i, j])
        if flags & 4:
            r += E[j, 8] * bend[j, 0] + E[j, 9] * bend[j, 1]
        g = P[j, 0]
        if flags & 3:
            for s in range(n):
                tt = 0.0
                for c in range(k):
                    tt += W[s, c] * T[c, j]
                out[s, j] = tt * g + r + noise[pos + s, j] + _torque_extra_sample_jit(tt, E, Z, j, flags)
        else:
            for s in range(n):
                tt = 0.0
                for c in range(k):
                    tt += W[s, c] * T[c, j]
                out[s, j] = tt * g + r + noise[pos + s, j]


def _torque_extra(tau: np.ndarray, E: np.ndarray, Z: np.ndarray, bend: np.ndarray, flags: int,
                  out: np.ndarray) -> None:
    """Add the torque sensors' state-dependent errors for true torques ``tau`` (n, 7) to ``out``:
    hysteresis (four play operators, half-widths ``E[:, :4]``, weight ``E[:, 4]``), motor heating
    (first order, ``E[:, 5:8]``) and the bending cross-talk (``E[:, 8:10]`` x ``bend`` (7, 2));
    ``Z`` the state, advanced in place."""
    n = tau.shape[0]
    for j in range(7):
        xt = 0.0
        if flags & 4:
            xt = E[j, 8] * bend[j, 0] + E[j, 9] * bend[j, 1]
        for s in range(n):
            out[s, j] += xt + _torque_extra_sample_jit(tau[s, j], E, Z, j, flags)


def _bending(cfrc_int: np.ndarray, subtree_com: np.ndarray, xanchor: np.ndarray, xmat: np.ndarray,
             jid: np.ndarray, body: np.ndarray, root: np.ndarray, perp: np.ndarray, out: np.ndarray) -> None:
    """Bending moment at each joint about two axes perpendicular to it (``SimCell``'s cross-talk
    input): the child body's interaction wrench ``cfrc_int`` (torque, force at the subtree's
    centre of mass ``subtree_com[root]``) moved to the joint anchor (``M + (c - p) x F``), turned
    into the child body's frame (``xmat``, body to world) and projected on ``perp`` (j, 3, 2)."""
    for r in range(jid.shape[0]):
        b = body[r]
        c = root[r]
        ja = jid[r]
        dx = subtree_com[c, 0] - xanchor[ja, 0]
        dy = subtree_com[c, 1] - xanchor[ja, 1]
        dz = subtree_com[c, 2] - xanchor[ja, 2]
        fx, fy, fz = cfrc_int[b, 3], cfrc_int[b, 4], cfrc_int[b, 5]
        mx = cfrc_int[b, 0] + dy * fz - dz * fy
        my = cfrc_int[b, 1] + dz * fx - dx * fz
        mz = cfrc_int[b, 2] + dx * fy - dy * fx
        lx = xmat[b, 0] * mx + xmat[b, 3] * my + xmat[b, 6] * mz
        ly = xmat[b, 1] * mx + xmat[b, 4] * my + xmat[b, 7] * mz
        lz = xmat[b, 2] * mx + xmat[b, 5] * my + xmat[b, 8] * mz
        for k in range(2):
            out[r, k] = perp[r, 0, k] * lx + perp[r, 1, k] * ly + perp[r, 2, k] * lz


# --------------------------------------------------------------------------------- F/T plate


def _plate_block(G: np.ndarray, state: np.ndarray, scratch: np.ndarray, load: np.ndarray,
                 oxy: np.ndarray, rows: np.ndarray, pos: int, t: np.ndarray, idx: np.ndarray,
                 out: np.ndarray, out_t: np.ndarray, last: np.ndarray) -> None:
    """One block of the plate's low-pass: ``G @ [state; inputs]`` (see ``LowPass.block_matrix``).

    Channels Fz, Tx, Ty carry the load (``load``, ``load * y``, ``-load * x`` with the offset
    ``oxy`` (1, 2) held for the block or (n, 2) per sample); ``state`` (s, 3) is advanced in
    place. ``out`` (m, 6) = noise/drift rows ``rows[pos:pos + m]`` plus the signal; ``out_t`` the
    output times ``t[idx]``; ``last`` (6,) the last output row (kept for ``tare``).
    """
    m = out.shape[0]
    s = state.shape[0]
    n = load.shape[0]
    per = oxy.shape[0] > 1
    for r in range(m + s):
        # in column order with fused multiply-adds: what the x86-64 BLAS (OpenBLAS, FMA) does
        # for this product, so the readings are bit for bit those of numpy's matrix product there
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for c in range(s):
            g = G[r, c]
            a0 = _fma(g, state[c, 0], a0)
            a1 = _fma(g, state[c, 1], a1)
            a2 = _fma(g, state[c, 2], a2)
        for c in range(n):
            g = G[r, s + c]
            u = load[c]
            o = c if per else 0
            a0 = _fma(g, u, a0)
            a1 = _fma(g, u * oxy[o, 1], a1)
            a2 = _fma(g, u * -oxy[o, 0], a2)
        if r < m:
            out[r, 0] = rows[pos + r, 0]
            out[r, 1] = rows[pos + r, 1]
            out[r, 2] = rows[pos + r, 2] + a0
            out[r, 3] = rows[pos + r, 3] + a1
            out[r, 4] = rows[pos + r, 4] + a2
            out[r, 5] = rows[pos + r, 5]
            out_t[r] = t[idx[r]]
        else:
            scratch[r - m, 0] = a0
            scratch[r - m, 1] = a1
            scratch[r - m, 2] = a2
    for c in range(s):
        state[c, 0] = scratch[c, 0]
        state[c, 1] = scratch[c, 1]
        state[c, 2] = scratch[c, 2]
    if m:
        for c in range(6):
            last[c] = out[m - 1, c]


# ------------------------------------------------------------------------- fingertip contacts

LOAD_FIELDS = 13
"""Values per finger in a loads vector (see :func:`grasp_split`)."""


def _grasp_split(fx: float, fy: float, fz: float, tx: float, ty: float, tz: float,
                 C: np.ndarray, out: np.ndarray) -> None:
    """Split a grasp-frame wrench over the two fingertips (``FingertipGrasp.loads``'s mechanics).

    ``C`` (10,): squeeze G, 1 / (2 h), mu, the Hertz patch constant, then both contact points
    (6, BioTac frames [m]). ``out`` (26,): per finger ``f`` at ``13 f``: normal, shear (x, y),
    torsion, contact (3), patch radius, friction usage, slip (1.0 / 0.0), the finger's force on
    the object (3).
    """
    g = C[0]
    inv2h = C[1]
    mu = C[2]
    kp = C[3]
    n1 = g + 0.5 * fx
    n2 = g - 0.5 * fx
    f1y = 0.5 * fy - tz * inv2h
    f2y = 0.5 * fy + tz * inv2h
    f1z = 0.5 * fz + ty * inv2h
    f2z = 0.5 * fz - ty * inv2h
    m = 0.5 * tx
    for f in range(2):
        b = LOAD_FIELDS * f
        if f == 0:
            n, sx, sy, tor = n1, -f1z, -f1y, m
            out[b + 10], out[b + 11], out[b + 12] = n1, f1y, f1z
        else:
            n, sx, sy, tor = n2, -f2z, f2y, -m
            out[b + 10], out[b + 11], out[b + 12] = -n2, f2y, f2z
        out[b + 4] = C[4 + 3 * f]
        out[b + 5] = C[5 + 3 * f]
        out[b + 6] = C[6 + 3 * f]
        if n <= 0.0:  # lost contact: this finger carries nothing
            out[b] = 0.0
            out[b + 1] = 0.0
            out[b + 2] = 0.0
            out[b + 3] = 0.0
            out[b + 7] = 0.0
            out[b + 8] = math.inf
            out[b + 9] = 1.0
            continue
        a = (kp * n) ** (1.0 / 3.0)
        usage = math.sqrt(sx * sx + sy * sy) / (mu * n) + abs(tor) / (0.1875 * math.pi * mu * n * a)
        out[b] = n
        out[b + 1] = sx
        out[b + 2] = sy
        out[b + 3] = tor
        out[b + 7] = a
        out[b + 8] = usage
        out[b + 9] = 1.0 if usage > 1.0 else 0.0


def _held_wrench_split(xmat: np.ndarray, xpos: np.ndarray, xipos: np.ndarray, xfrc: np.ndarray,
                       body_mass: np.ndarray, ids: np.ndarray, m_c: float, dt: float, gravity: float,
                       hist: np.ndarray, C: np.ndarray, out: np.ndarray) -> None:
    """The wrench the gripper applies to cup + water (grasp frame), split over the fingertips.

    Quasi-static weight of the held mass at its combined centre of mass, plus its inertia from
    the second difference of that centre over the last ticks (``hist`` (7,): the two previous
    centres and how many are known), minus the forces the world applies to the cup itself
    (``xfrc``: slosh and jet). ``ids``: grasp site, liquid body, cup body. ``out`` as
    :func:`grasp_split`.
    """
    gs = ids[0]
    b = ids[1]
    cup = ids[2]
    m_l = body_mass[b]
    mt = m_l + m_c
    cx = (xipos[b, 0] * m_l + xipos[cup, 0] * m_c) / mt
    cy = (xipos[b, 1] * m_l + xipos[cup, 1] * m_c) / mt
    cz = (xipos[b, 2] * m_l + xipos[cup, 2] * m_c) / mt
    fx = 0.0
    fy = 0.0
    fz = mt * gravity
    if hist[6] >= 2.0:
        k = mt / (dt * dt)
        fx += k * (cx - 2 * hist[3] + hist[0])
        fy += k * (cy - 2 * hist[4] + hist[1])
        fz += k * (cz - 2 * hist[5] + hist[2])
    if hist[6] >= 1.0:
        hist[0], hist[1], hist[2] = hist[3], hist[4], hist[5]
    else:
        hist[0], hist[1], hist[2] = cx, cy, cz
    hist[3], hist[4], hist[5] = cx, cy, cz
    hist[6] = 2.0
    fx, fy, fz = fx - xfrc[cup, 0], fy - xfrc[cup, 1], fz - xfrc[cup, 2]
    rx, ry, rz = cx - xpos[gs, 0], cy - xpos[gs, 1], cz - xpos[gs, 2]
    tx, ty, tz = ry * fz - rz * fy, rz * fx - rx * fz, rx * fy - ry * fx
    R = xmat[gs]
    _grasp_split_jit(R[0] * fx + R[3] * fy + R[6] * fz, R[1] * fx + R[4] * fy + R[7] * fz,
                     R[2] * fx + R[5] * fy + R[8] * fz, R[0] * tx + R[3] * ty + R[6] * tz,
                     R[1] * tx + R[4] * ty + R[7] * tz, R[2] * tx + R[5] * ty + R[8] * tz, C, out)


# ---------------------------------------------------------------------------- BioTac electrodes


def _compression(lv: np.ndarray, Q: np.ndarray, K: np.ndarray, u: np.ndarray) -> None:
    """Skin compression over each electrode in units of the saturation depth, into ``u`` (2, 19).

    ``lv``: loads vector of :func:`grasp_split`; ``Q`` (19, 6) per electrode: -2 p (its skin
    point [mm], 3), |p|^2, normal (x, y); ``K`` (:data:`BT_K_SIZE`,): 1 / shear stiffness, max
    skin shift, kernel^2, skew kernel^2, peak constant, skew per N, ..., ``K[14]`` the shear's
    lever over the core [mm] (0: off).
    """
    inv_kt, max_shift, lam2, lamh2, amp, skew = K[0], K[1], K[2], K[3], K[4], K[5]
    lever = K[14]
    ne = Q.shape[0]
    for f in range(2):
        b = LOAD_FIELDS * f
        n = lv[b]
        if n <= 0.0:  # out of contact
            for e in range(ne):
                u[f, e] = 0.0
            continue
        sx = lv[b + 1]
        sy = lv[b + 2]
        # the skin (and the patch on it) slides with the shear over the fixed electrodes,
        # linearly at first and at most max_skin_shift_mm (the skin is tethered)
        shift = math.sqrt(sx * sx + sy * sy) * inv_kt
        kk = (max_shift * math.tanh(shift / max_shift) / shift if shift > 1e-12 else 1.0) * inv_kt
        if lever != 0.0:
            # the shear acts on the skin's surface, ``lever`` above the core the pressure is
            # read on: its moment shear * lever moves the pressure centre by moment / N
            kk += lever / n
        px = lv[b + 4] * 1e3 + sx * kk
        py = lv[b + 5] * 1e3 + sy * kk
        pz = lv[b + 6] * 1e3
        cc = px * px + py * py + pz * pz
        ar = lv[b + 7] * 1e3
        a2 = 0.2 * ar * ar  # variance of a Hertz pressure disc along one axis
        s2 = lam2 + a2
        s = -0.5 / s2
        # peak N / k * lam^2 / s2: the compressed volume grows with N as the patch widens
        g3 = s * cc + math.log(n * amp / s2)
        sh = -0.5 / (lamh2 + a2)
        gx, gy, gz = s * px, s * py, s * pz
        hx, hy, hz, h3 = sh * px, sh * py, sh * pz, sh * cc
        wx, wy = skew * sx, skew * sy
        for e in range(ne):
            eg = math.exp(gx * Q[e, 0] + gy * Q[e, 1] + gz * Q[e, 2] + g3 + s * Q[e, 3])
            es = math.exp(hx * Q[e, 0] + hy * Q[e, 1] + hz * Q[e, 2] + h3 + sh * Q[e, 3])
            u[f, e] = es * (wx * Q[e, 4] + wy * Q[e, 5]) + eg


BT_K_SIZE = 15
"""Length of the BioTac kernels' constants ``K``: 0-5 the compression's (:func:`compression`),
6-7 creep fraction and time, 8-13 the fluid-film transduction (share, 1 / closure depth in
saturation units, divider ratio, 4 eps^2, the resting divider reading V0, 1 / (1 - V0)), 14 the
shear's lever over the core [mm]."""


def _film_law(v: float, K: np.ndarray) -> float:
    """The fluid-film transduction of a compression ``v`` (saturation units): 0 at rest, toward 1
    as the film over the electrode closes (``BioTacPair``'s docstring; constants ``K[9:14]``)."""
    f = 1.0 - v * K[9]
    fs = 0.5 * (f + math.sqrt(f * f + K[11]))
    return (1.0 / (1.0 + K[10] * fs) - K[12]) * K[13]


def _electrodes(lv: np.ndarray, contact: bool, t: float, rows: np.ndarray, pos: int,
                drift: np.ndarray, gk: np.ndarray, Q: np.ndarray, K: np.ndarray, u: np.ndarray,
                slow: np.ndarray, st: np.ndarray, out: np.ndarray) -> None:
    """One 100 Hz reading of both BioTacs (``BioTacPair.sample``'s model), into ``out`` (2, 19).

    ``rows[pos]``: the sample's baseline + noise row, ``drift``: the drift now (2, 19); ``gk``: the
    per-electrode full scale; ``lv``, ``Q``, ``K[:6]`` as :func:`compression` (``lv`` ignored
    without ``contact``), ``K[6:8]``: creep fraction and time, ``K[8:14]`` the fluid-film
    transduction (share 0: the tanh saturation alone); ``u`` (2, 19) scratch. Creep
    state: ``slow`` (2, 19) and ``st`` (2,) = (time of the last sample, slow state valid).
    """
    ne = Q.shape[0]
    if not contact:
        st[1] = 0.0
        for f in range(2):
            for e in range(ne):
                x = rows[pos, f, e] + drift[f, e]
                out[f, e] = np.int16(min(max(x, 0.0), 4095.0))
        return
    _compression_jit(lv, Q, K, u)
    c = K[6]
    film = K[8]
    # standard linear solid: (1 - c) follows the load at once, c relaxes toward it (exact
    # first-order step between samples); started at the first contact as if held long
    a = 1.0 - math.exp(-max(t - st[0], 0.0) / K[7]) if (c > 0.0 and st[1] != 0.0) else 0.0
    for f in range(2):
        for e in range(ne):
            v = u[f, e]
            if c > 0.0:
                if st[1] == 0.0:
                    slow[f, e] = v
                else:
                    slow[f, e] += a * (v - slow[f, e])
                v = v * (1.0 - c) + c * slow[f, e]
            if film != 0.0:
                r = (1.0 - film) * math.tanh(v) + film * _film_law_jit(v, K)
            else:
                r = math.tanh(v)
            x = rows[pos, f, e] + drift[f, e] - r * gk[f, e]
            out[f, e] = np.int16(min(max(x, 0.0), 4095.0))
    if c > 0.0:
        st[0] = t
        st[1] = 1.0


# ------------------------------------------------------------------------------ logger windows


def _window_push(block: np.ndarray, bsums: np.ndarray, buf: np.ndarray, total: np.ndarray, st: np.ndarray,
                 mean: np.ndarray) -> None:
    """One block into a rolling window kept as per-block sums (``RollingMean``'s block mode).

    ``block`` (n, d) with n the window's block size; ``bsums`` (k, d) the sums of the last k
    blocks, ``buf`` (k n, d) their samples, ``total`` (d,) the running sum; ``st`` (3,): next
    block slot, blocks held, pushes since the sum was last recomputed exactly. ``mean`` (d,)
    receives the window mean. The arithmetic is numpy's of the same steps (rows summed in order).
    """
    n = block.shape[0]
    d = block.shape[1]
    k = bsums.shape[0]
    p = st[0]
    full = st[1] == k
    start = p * n
    for j in range(d):
        new = 0.0
        for i in range(n):
            x = block[i, j]
            new += x
            buf[start + i, j] = x
        if full:
            total[j] += new - bsums[p, j]
        else:
            total[j] += new
        bsums[p, j] = new
    if not full:
        st[1] += 1
    st[0] = (p + 1) % k
    # a running sum accumulates rounding error; recompute it exactly now and then
    st[2] += 1
    if st[2] >= 100 * k:
        for j in range(d):
            acc = 0.0
            for b in range(st[1]):
                acc += bsums[b, j]
            total[j] = acc
        st[2] = 0
    count = st[1] * n
    for j in range(d):
        mean[j] = total[j] / count


def _ring_push(block: np.ndarray, buf: np.ndarray, total: np.ndarray, st: np.ndarray, mean: np.ndarray) -> None:
    """Samples into a rolling window kept as a ring (``RollingMean``'s general path), then its
    sum afresh and its mean.

    ``block`` (n, d); ``buf`` (L, d) the ring; ``st[3]``, ``st[4]``: the next write position
    and the samples held. The sum runs over the ring's rows in order, as numpy's axis-0 sum.
    """
    n = block.shape[0]
    L = buf.shape[0]
    d = buf.shape[1]
    if n >= L:
        for i in range(L):
            for j in range(d):
                buf[i, j] = block[n - L + i, j]
        pos = 0
        count = L
    else:
        pos = st[3]
        for i in range(n):
            r = pos + i
            if r >= L:
                r -= L
            for j in range(d):
                buf[r, j] = block[i, j]
        pos = (pos + n) % L
        count = st[4] + n
        if count > L:
            count = L
    st[3] = pos
    st[4] = count
    for j in range(d):
        acc = buf[0, j]
        for r in range(1, count):
            acc += buf[r, j]
        total[j] = acc
        mean[j] = acc / count


def _log_row(row: np.ndarray, cols: np.ndarray, t: float, q: np.ndarray, dq: np.ndarray, tau: np.ndarray,
             wrench: np.ndarray, ee0: np.ndarray, bt: np.ndarray, bt0: np.ndarray, wrist: int,
             scal: np.ndarray) -> None:
    """One logged row (``PourLogger.tick``): ``cols`` (13,) the first column of t, q, dq, tau,
    the EE wrench, the BioTacs, then wrist position and velocity, and the columns of the 8
    values in ``scal`` (tilt, Fz, lip height, true poured, state, feedback, reference, command)."""
    row[cols[0]] = t
    for j in range(q.shape[0]):
        row[cols[1] + j] = q[j]
        row[cols[2] + j] = dq[j]
        row[cols[3] + j] = tau[j]
    for j in range(6):
        row[cols[4] + j] = wrench[j] - ee0[j]
    for j in range(bt.shape[0]):
        row[cols[5] + j] = bt[j] - bt0[j]
    row[cols[6]] = q[wrist]
    row[cols[7]] = dq[wrist]
    for j in range(8):
        row[cols[8 + j]] = scal[j]


# ------------------------------------------------------------------------------------ the liquid

# Liquid state S (float64): indices
L_T, L_THETA, L_V, L_BETA, L_DBETA, L_BETAY, L_DBETAY, L_THETAS, L_HEAD, L_AREA = range(10)
L_COMX, L_COMY, L_COMZ, L_VPAR, L_VPERP, L_RECEIVED, L_SPILLED, L_LASTLAND, L_HASPOSE = range(10, 19)
L_POSE = 19  # 6 values: lip x, y, sin, cos of the tilt, pour direction x, y
L_HASLIP, L_LIP = 25, 26  # 3 values
L_FIRST_T, L_ONSET, L_NPARCELS = 29, 30, 31
L_STATE = 32
"""Length of the liquid's state vector."""
# Liquid constants K: indices
(K_C, K_ZETA, K_HW, K_EXIT, K_R, K_H, K_ZHDV, K_DAMPED, K_RRAD, K_RCX, K_RCY, K_RBOT, K_RTOP, K_RCAP,
 K_RPIRR, K_RHO, K_G, K_XI, K_EMPTY, K_MAXSPEED2, K_MINAREA) = range(21)
"""... receiver radius, centre x, y, bottom, rim height (NaN: none), capacity (NaN: none), pi r r;
water density, gravity, the slosh mode's root, the empty volume, the largest squared speed of
a motion, the smallest surface area (the liquid module's constants)."""
K_SIZE = 21
# Step outputs O: indices
(O_DV, O_VEXIT, O_HEAD, O_THETAS, O_V1, O_MASS, O_COMX, O_COMY, O_COMZ, O_FX, O_FY, O_FZ, O_FIRST, O_LANDED,
 O_LANDX, O_LANDY, O_RECEIVED, O_SPILLED) = range(18)
O_SIZE = 18

def _bisect_right(row: np.ndarray, x: float) -> int:
    lo = 0
    hi = row.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if x < row[mid]:
            hi = mid
        else:
            lo = mid + 1
    return lo


def _lookup_row(V: np.ndarray, D: np.ndarray, i: int, volume: float, out: np.ndarray, o: int) -> None:
    top = V.shape[1] - 2
    row = V[i]
    j = _bisect_right_jit(row, volume) - 1
    j = 0 if j < 0 else (top if j > top else j)
    v0 = row[j]
    dv = row[j + 1] - v0
    f = (volume - v0) / dv if dv > 0.0 else 0.0
    for c in range(4):
        e0 = D[i, j, c]
        out[o + c] = e0 + f * (D[i, j + 1, c] - e0)


def _lookup(V: np.ndarray, D: np.ndarray, row_step: float, volume: float, theta: float,
            scratch: np.ndarray) -> tuple[float, float, float, float]:
    """``Container.lookup``: (head, surface area, com x, com z) of ``volume`` at surface tilt ``theta``."""
    if theta <= 0.0:
        theta = 0.0
    elif theta >= math.pi:
        theta = math.pi
    x = theta / row_step
    i = int(x)
    if i >= V.shape[0] - 1:
        i = V.shape[0] - 2
    w = x - i
    _lookup_row_jit(V, D, i, volume, scratch, 0)
    _lookup_row_jit(V, D, i + 1, volume, scratch, 4)
    a = scratch
    return (a[0] + w * (a[4] - a[0]), a[1] + w * (a[5] - a[1]), a[2] + w * (a[6] - a[2]),
            a[3] + w * (a[7] - a[3]))


def _liquid_step(S: np.ndarray, K: np.ndarray, zh_tab: np.ndarray, P: np.ndarray, V: np.ndarray, D: np.ndarray,
                 ret: np.ndarray, weir: np.ndarray, ext: np.ndarray, CT: np.ndarray, dt: float, theta: float,
                 theta_rate: float, lx: float, ly: float, lz: float, dx: float, dy: float, load: np.ndarray,
                 impact: np.ndarray, landed: np.ndarray, scratch: np.ndarray, out: np.ndarray) -> None:
    """``Liquid.step`` (see :mod:`pourfeel.sim.liquid`): the same operations in the same order.

    ``S`` the state (``L_*``), ``K`` the constants (``K_*``), ``zh_tab`` the hinge height per
    volume step, ``P`` (capacity, 8) the parcels in flight (``S[L_NPARCELS]`` of them; the caller
    keeps one row free), ``V`` ... ``CT`` the container's :meth:`kernel_tables`. ``load``,
    ``impact``, ``landed`` (n,): the tick's receiver load samples (written when something
    landed, ``out[O_LANDED]``). ``out`` receives the step's results (``O_*``).
    """
    total, ret_step, row_step, ext_dt, ext_dv, _rim, weir_top = CT[0], CT[1], CT[2], CT[3], CT[4], CT[5], CT[6]
    _RHO, _G, _XI_1, _EMPTY, _MAX_SPEED2, _MIN_AREA = K[K_RHO], K[K_G], K[K_XI], K[K_EMPTY], K[K_MAXSPEED2], K[K_MINAREA]
    t0 = S[L_T]
    t1 = t0 + dt
    theta0 = S[L_THETA]
    v0 = S[L_V]
    st = math.sin(theta)
    ct = math.cos(theta)

    # -- slosh: hinge motion -> impulses, then the exact damped response over the tick
    x = v0 / K[K_ZHDV]
    j = int(x)
    top = zh_tab.shape[0] - 1
    zh = zh_tab[top] if j >= top else zh_tab[j] + (x - j) * (zh_tab[j + 1] - zh_tab[j])
    ax = -K[K_R]
    az = zh - K[K_H]
    if S[L_HASPOSE] == 0.0:
        v_par = 0.0
        v_perp = 0.0
    else:
        plx, ply, pst, pct, pdx, pdy = (S[L_POSE], S[L_POSE + 1], S[L_POSE + 2], S[L_POSE + 3], S[L_POSE + 4],
                                        S[L_POSE + 5])
        horiz = ax * ct + az * st
        ph = ax * pct + az * pst
        vx = (lx + horiz * dx - plx - ph * pdx) / dt
        vy = (ly + horiz * dy - ply - ph * pdy) / dt
        if vx * vx + vy * vy <= _MAX_SPEED2:
            v_par = vx * dx + vy * dy
            v_perp = vy * dx - vx * dy
        else:  # a kinematic jump of the arm, not a motion: no impulse
            v_par = S[L_VPAR]
            v_perp = S[L_VPERP]
    S[L_HASPOSE] = 1.0
    S[L_POSE], S[L_POSE + 1], S[L_POSE + 2], S[L_POSE + 3], S[L_POSE + 4], S[L_POSE + 5] = lx, ly, st, ct, dx, dy

    beta0 = S[L_BETA]
    area0 = S[L_AREA]
    if v0 > _EMPTY:
        th_s = S[L_THETAS]
        tha = -th_s if th_s < 0.0 else th_s
        # Container.surface_extent_fast
        if tha >= math.pi:
            tha = math.pi
        xe = tha / ext_dt
        ie = int(xe)
        if ie >= ext.shape[0] - 1:
            ie = ext.shape[0] - 2
        we = xe - ie
        ye = v0 / ext_dv
        if ye <= 0.0:
            ye = 0.0
        je = int(ye)
        if je >= ext.shape[1] - 1:
            je = ext.shape[1] - 2
        fe = ye - je
        ea = ext[ie, je] + fe * (ext[ie, je + 1] - ext[ie, je])
        eb = ext[ie + 1, je] + fe * (ext[ie + 1, je + 1] - ext[ie + 1, je])
        extent = ea + we * (eb - ea)
        k = 2.0 * _XI_1 / (extent if extent > 1e-4 else 1e-4)
        kh = k * v0 / (area0 if area0 > _MIN_AREA else _MIN_AREA)
        th_kh = math.tanh(kh if kh < 40.0 else 40.0)
        w2 = _G * k * th_kh
        w = math.sqrt(w2)
        frac = 2.0 * th_kh / ((_XI_1 * _XI_1 - 1.0) * kh)
        length = 1.0 / (k * th_kh)
        zw = K[K_ZETA] * w
        db = S[L_DBETA] - (v_par - S[L_VPAR]) * k * th_kh
        dby = S[L_DBETAY] - (v_perp - S[L_VPERP]) * k * th_kh
        force = -2.0 * zw * theta_rate
        beq = force / w2
        wd = w * K[K_DAMPED]
        e = math.exp(-zw * dt)
        ph = wd * dt
        cd = math.cos(ph)
        sd = math.sin(ph) / wd
        b = beta0 - beq
        by = S[L_BETAY]
        beta1 = e * (b * cd + (db + zw * b) * sd) + beq
        db1 = e * (db * cd - (w2 * b + zw * db) * sd)
        by1 = e * (by * cd + (dby + zw * by) * sd)
        dby1 = e * (dby * cd - (w2 * by + zw * dby) * sd)
        ddb1 = force - 2.0 * zw * db1 - w2 * beta1
        ddby1 = -2.0 * zw * dby1 - w2 * by1
    else:
        frac = 0.0
        length = 0.0
        beta1 = db1 = by1 = dby1 = ddb1 = ddby1 = 0.0
    S[L_VPAR] = v_par
    S[L_VPERP] = v_perp

    # -- outflow over the lip, at mid-tick (midpoint in tilt and in volume)
    theta_s_mid = 0.5 * (theta0 + theta + beta0 + beta1)
    dv = 0.0
    v_exit = 0.0
    if theta_s_mid > 0.0 and v0 > 0.0:
        ts0 = S[L_THETAS]
        if ts0 > 0.0 and area0 > _MIN_AREA:
            area = area0
            # Container.retained_volume_fast at ts0 and at theta_s_mid
            r_a = _retained(ret, ret_step, total, ts0)
            r_b = _retained(ret, ret_step, total, theta_s_mid)
            eta = S[L_HEAD] + (r_a - r_b) / area
        else:
            eta, area, _cx, _cz = _lookup_jit(V, D, row_step, v0, theta_s_mid, scratch)
            if area < _MIN_AREA:
                area = _MIN_AREA
        he = eta - K[K_HW]
        if he > 0.0:
            c = K[K_C]
            he_mid = he - 0.5 * c * _weir_flow(weir, weir_top, he, theta_s_mid) * dt / area
            if he_mid > 0.0:
                dv = c * _weir_flow(weir, weir_top, he_mid, theta_s_mid) * dt
                cap = he * area
                if dv > cap:
                    dv = cap
                if dv > v0:
                    dv = v0
                v_exit = K[K_EXIT] * math.sqrt(2.0 * _G * he_mid)

    first = 0.0
    if dv > 0.0:
        v1 = v0 - dv if dv < v0 else 0.0
        S[L_V] = v1
        if math.isnan(S[L_FIRST_T]):
            S[L_FIRST_T] = t0
            S[L_ONSET] = 0.5 * (theta0 + theta)
            first = 1.0
        _release(S, K, P, dv, dt, t0, t1, lx, ly, lz, dx, dy, v_exit)
    else:
        v1 = v0
    S[L_HASLIP] = 1.0
    S[L_LIP], S[L_LIP + 1], S[L_LIP + 2] = lx, ly, lz

    # -- landings and the receiver load within the tick
    received0 = S[L_RECEIVED]
    spilled0 = S[L_SPILLED]
    n = load.shape[0]
    out[O_LANDED] = 0.0
    out[O_LANDX] = math.nan
    out[O_LANDY] = math.nan
    if S[L_NPARCELS] > 0.0 and P[0, 0] < t1:
        _land(S, K, P, t0, t1, impact, landed, out)
        wg = _RHO * _G
        acc = received0
        for i in range(n):
            dvj = landed[i]
            load[i] = wg * (acc + 0.5 * dvj) + impact[i]
            acc += dvj
        out[O_LANDED] = 1.0

    # -- the liquid body at the end of the tick
    theta_s1 = theta + beta1
    if v1 > _EMPTY:
        if theta_s1 >= 0.0:
            head, area, cx, cz = _lookup_jit(V, D, row_step, v1, theta_s1, scratch)
        else:
            head, area, cx, cz = _lookup_jit(V, D, row_step, v1, -theta_s1, scratch)
            cx = -cx
    else:
        head, area, cx, cz = -K[K_H], area0, 0.0, 0.0
    S[L_HEAD] = head
    S[L_AREA] = area
    S[L_COMX] = cx
    S[L_COMY] = frac * length * by1
    S[L_COMZ] = cz
    S[L_THETAS] = theta_s1
    S[L_THETA] = theta
    S[L_T] = t1
    S[L_BETA], S[L_DBETA], S[L_BETAY], S[L_DBETAY] = beta1, db1, by1, dby1

    mass = _RHO * v1
    ml = mass * frac * length
    # a rigid body at the COM misses the sloshing mass's own acceleration along the surface
    # tangent (cos theta, 0, sin theta) and across it; the jet pushes back along -tangent
    f_t = -ml * ddb1 - _RHO * dv / dt * v_exit
    out[O_DV], out[O_VEXIT], out[O_HEAD], out[O_THETAS], out[O_V1], out[O_MASS] = dv, v_exit, head, theta_s1, v1, mass
    out[O_COMX], out[O_COMY], out[O_COMZ] = S[L_COMX], S[L_COMY], S[L_COMZ]
    out[O_FX], out[O_FY], out[O_FZ] = f_t * ct, -ml * ddby1, f_t * st
    out[O_FIRST] = first
    out[O_RECEIVED] = S[L_RECEIVED] - received0
    out[O_SPILLED] = S[L_SPILLED] - spilled0


def _retained_py(ret: np.ndarray, ret_step: float, total: float, theta: float) -> float:
    if theta <= 0.0:
        return total
    x = theta / ret_step
    i = int(x)
    if i >= ret.shape[0] - 1:
        return ret[ret.shape[0] - 1]
    f = x - i
    return ret[i] + f * (ret[i + 1] - ret[i])


def _weir_flow_py(weir: np.ndarray, weir_top: float, head: float, theta: float) -> float:
    if head <= 0.0:
        return 0.0
    s = math.sin(theta)
    if s < 1e-6:
        s = 1e-6
    hp = head / s
    nw = weir.shape[0] - 1
    if hp >= weir_top:
        g = weir[nw] * (weir_top / hp) ** 1.5
    else:
        x = math.sqrt(hp / weir_top) * nw
        i = int(x)
        g = weir[i] + (x - i) * (weir[i + 1] - weir[i]) if i < nw else weir[nw]
    return head * head / math.sqrt(s) * g


def _release_py(S: np.ndarray, K: np.ndarray, P: np.ndarray, dv: float, dt: float, t0: float, t1: float,
                lx: float, ly: float, lz: float, dx: float, dy: float, v_exit: float) -> None:
    """Turn this tick's outflow into a parcel and find where and when it lands."""
    _G, _MAX_SPEED2 = K[K_G], K[K_MAXSPEED2]
    px, py, pz = lx, ly, lz
    vlx = vly = vlz = 0.0
    if S[L_HASLIP] != 0.0:
        p0, p1, p2 = S[L_LIP], S[L_LIP + 1], S[L_LIP + 2]
        vlx, vly, vlz = (lx - p0) / dt, (ly - p1) / dt, (lz - p2) / dt
        if vlx * vlx + vly * vly + vlz * vlz <= _MAX_SPEED2:
            px, py, pz = 0.5 * (lx + p0), 0.5 * (ly + p1), 0.5 * (lz + p2)
        else:
            vlx = vly = vlz = 0.0
    vx, vy, vz = v_exit * dx + vlx, v_exit * dy + vly, vlz
    radius = K[K_RRAD]
    cxr, cyr = K[K_RCX], K[K_RCY]
    surf = K[K_RBOT] + S[L_RECEIVED] / K[K_RPIRR]
    drop = pz - surf
    if drop > 0.0:
        vimp = math.sqrt(vz * vz + 2.0 * _G * drop)
        tf = (vz + vimp) / _G
    else:
        vimp, tf = abs(vz), 0.0
    xl, yl = px + vx * tf, py + vy * tf
    r2 = radius * radius
    inside = (xl - cxr) ** 2 + (yl - cyr) ** 2 <= r2
    rtop = K[K_RTOP]
    if inside and not math.isnan(rtop):
        # the stream must also pass through the opening at the rim
        rim = K[K_RBOT] + rtop
        if pz > rim:
            tr = (vz + math.sqrt(vz * vz + 2.0 * _G * (pz - rim))) / _G
            inside = (px + vx * tr - cxr) ** 2 + (py + vy * tr - cyr) ** 2 <= r2
    start = t0 + tf
    if start < S[L_LASTLAND]:
        start = S[L_LASTLAND]  # keep parcels ordered by landing start
    S[L_LASTLAND] = start
    k = int(S[L_NPARCELS])
    P[k, 0], P[k, 1], P[k, 2], P[k, 3] = start, start + (t1 - t0), dv, dv
    P[k, 4], P[k, 5], P[k, 6], P[k, 7] = vimp, xl, yl, 1.0 if inside else 0.0
    S[L_NPARCELS] = k + 1


def _land_py(S: np.ndarray, K: np.ndarray, P: np.ndarray, t0: float, t1: float, impact: np.ndarray,
             landed: np.ndarray, out: np.ndarray) -> None:
    """Land what reaches the receiver's surface (or the floor) within [t0, t1]."""
    _RHO = K[K_RHO]
    n = impact.shape[0]
    for j in range(n):
        impact[j] = 0.0
        landed[j] = 0.0
    delta = (t1 - t0) / n
    cap = K[K_RCAP]
    has_cap = not math.isnan(cap)
    done = 0
    npar = int(S[L_NPARCELS])
    for q in range(npar):
        a = P[q, 0]
        if a >= t1:
            break
        b = P[q, 1]
        lo = a if a > t0 else t0
        if b <= t1:
            portion = P[q, 2]
            P[q, 2] = 0.0
            done += 1
            hi = b
        else:
            hi = t1
            portion = P[q, 3] * (hi - lo) / (b - a)
            if portion > P[q, 2]:
                portion = P[q, 2]
            P[q, 2] -= portion
        out[O_LANDX] = P[q, 5]
        out[O_LANDY] = P[q, 6]
        if P[q, 7] == 0.0:
            S[L_SPILLED] += portion
            continue
        inside = portion
        if has_cap and S[L_RECEIVED] + portion > cap:
            inside = max(cap - S[L_RECEIVED], 0.0)
            S[L_SPILLED] += portion - inside
        S[L_RECEIVED] += inside
        if inside <= 0.0 or hi <= lo:
            continue
        # spread over the load samples: uniform rate between lo and hi
        rate = inside / (hi - lo)
        flux = _RHO * P[q, 4] * rate / delta  # impact force while landing [N], per unit overlap
        x0 = (lo - t0) / delta
        x1 = (hi - t0) / delta
        j0 = int(x0)
        j1 = int(x1)
        if j1 >= n:
            j1 = n - 1
        if j0 >= j1:
            ov = hi - lo
            landed[j0] += rate * ov
            impact[j0] += flux * ov
            continue
        ov = (j0 + 1 - x0) * delta
        landed[j0] += rate * ov
        impact[j0] += flux * ov
        full_v = rate * delta
        full_f = flux * delta
        for j in range(j0 + 1, j1):
            landed[j] += full_v
            impact[j] += full_f
        ov = (x1 - j1) * delta
        landed[j1] += rate * ov
        impact[j1] += flux * ov
    if done:  # drop the parcels that have landed completely, keeping the order
        w = 0
        for q in range(npar):
            if P[q, 2] > 0.0 or P[q, 0] >= t1:
                if w != q:
                    for c in range(8):
                        P[w, c] = P[q, c]
                w += 1
        S[L_NPARCELS] = w


# -------------------------------------------------------------------------------- compilation

_A3 = _f8[:, :, ::1]
_SIGS: dict[str, tuple[Callable, tuple]] = {
    "liquid_step": (_liquid_step, (nt.void(_A1, _A1, _A1, _A2, _A2, _A3, _A1, _A1, _A2, _A1, _f8, _f8, _f8, _f8, _f8,
                                           _f8, _f8, _f8, _A1, _A1, _A1, _A1, _A1),)),
    "substeps": (_substeps, (_f8(_i8, _i8, _i8, _A1, _A1, _i8[::1], _A2, _i8, _f8, _f8, _f8, _f8, _f8),)),
    "substeps_profile": (_substeps_profile, (_f8(_i8, _i8, _i8, _A1, _A1, _i8[::1], _A2, _i8, _A1, _f8, _f8, _f8),)),
    "torque_block": (_torque_block, (nt.void(_A2, _A2, _A2, _A1, _A1, _A1, _A2, _i8, _f8, _A2, _i8,
                                             _A2, _A2, _A2, _A2, _i8),)),
    "torque_extra": (_torque_extra, (nt.void(_A2, _A2, _A2, _A2, _i8, _A2),)),
    "bending": (_bending, (nt.void(_A2, _A2, _A2, _A2, _i8[::1], _i8[::1], _i8[::1], _f8[:, :, ::1], _A2),)),
    "plate_block": (_plate_block, (nt.void(_A2, _A2, _A2, _A1, _A2, _A2, _i8, _A1, _i8[::1], _A2, _A1,
                                           _A1),)),
    "held_wrench_split": (_held_wrench_split, (nt.void(_A2, _A2, _A2, _A2, _A1, _i8[::1], _f8, _f8, _f8, _A1,
                                                       _A1, _A1),)),
    "grasp_split": (_grasp_split, (nt.void(_f8, _f8, _f8, _f8, _f8, _f8, _A1, _A1),)),
    "window_push": (_window_push, (nt.void(_A2, _A2, _A2, _A1, _i8[::1], _A1),
                                   nt.void(_i2[:, ::1], _A2, _A2, _A1, _i8[::1], _A1))),
    "ring_push": (_ring_push, (nt.void(_A2, _A2, _A1, _i8[::1], _A1), nt.void(_i2[:, ::1], _A2, _A1, _i8[::1], _A1))),
    "log_row": (_log_row, (nt.void(_A1, _i8[::1], _f8, _A1, _A1, _A1, _A1, _A1, _A1, _A1, _i8, _A1),)),
    "compression": (_compression, (nt.void(_A1, _A2, _A1, _A2),)),
    "electrodes": (_electrodes, (nt.void(_A1, nt.boolean, _f8, _A3, _i8, _A2, _A2, _A2, _A1, _A2, _A2, _A1,
                                         _i2[:, ::1]),)),
}

_torque_extra_sample_jit = numba.njit(cache=False, error_model="numpy")(_torque_extra_sample)
"""One sample's hysteresis and heating, as called from inside the torque kernels (compiled into them)."""
_grasp_split_jit = numba.njit(cache=False, error_model="numpy")(_grasp_split)
"""The split as called from inside :func:`held_wrench_split` (compiled into it)."""
_compression_jit = numba.njit(cache=False, error_model="numpy")(_compression)
"""The compression as called from inside :func:`electrodes` (compiled into it)."""
_film_law_jit = numba.njit(cache=False, error_model="numpy")(_film_law)
"""The fluid-film law as called from inside :func:`electrodes` (compiled into it)."""
_bisect_right_jit = numba.njit(cache=False)(_bisect_right)
_lookup_row_jit = numba.njit(cache=False)(_lookup_row)
_lookup_jit = numba.njit(cache=False)(_lookup)
_retained = numba.njit(cache=False)(_retained_py)
_weir_flow = numba.njit(cache=False)(_weir_flow_py)
_release = numba.njit(cache=False)(_release_py)
_land = numba.njit(cache=False)(_land_py)
"""Pieces of :func:`liquid_step` (compiled into it)."""

_lock = threading.Lock()
_ready: dict[str, Any] = {}
_warmup: dict[str, float] = {}
_notes: dict[str, str] = {}


def _build(name: str) -> tuple[Any, str]:
    from pourfeel.estimators.jit import cache_in_checked_folder

    py, sigs = _SIGS[name]
    disp = numba.njit(cache=False, nogil=True, boundscheck=False, error_model="numpy")(py)
    where = cache_in_checked_folder(disp)
    note = "compiled in memory (cache refused)" if where is None else f"cached in {where}"
    for sig in sigs:
        disp.compile(sig)  # loaded from the cache when it is there, else compiled (and saved)
    return disp, note


def kernel(name: str) -> Any:
    """The compiled kernel ``name`` (one of :data:`NAMES`), built or loaded on first use."""
    fn = _ready.get(name)
    if fn is not None:
        return fn
    with _lock:
        fn = _ready.get(name)
        if fn is None:
            t0 = time.perf_counter()
            fn, _notes[name] = _build(name)
            _warmup[name] = time.perf_counter() - t0
            _ready[name] = fn
    return fn


def warm_up() -> float:
    """Get every kernel ready now; returns the seconds that took in this process (0 when they were)."""
    t0 = time.perf_counter()
    for name in NAMES:
        kernel(name)
    return time.perf_counter() - t0


def warmup_seconds() -> dict[str, float]:
    """Seconds each kernel took to get ready (compile or cache load) in this process."""
    return dict(_warmup)


def notes() -> dict[str, str]:
    """Where each built kernel came from (its cache folder, or compiled in memory)."""
    return dict(_notes)


# ------------------------------------------------------------------ the logger's tick, fused

_ring_push_jit = numba.njit(cache=False, error_model="numpy")(_ring_push)
"""The ring push as called from inside :func:`log_tick` (compiled into it)."""


def _log_tick(tau: np.ndarray, tbuf: np.ndarray, tsum: np.ndarray, tst: np.ndarray, tmean: np.ndarray,
              bt: np.ndarray, bbuf: np.ndarray, bsum: np.ndarray, bst: np.ndarray, bmean: np.ndarray,
              row: np.ndarray, cols: np.ndarray, t: float, q: np.ndarray, dq: np.ndarray, bt0: np.ndarray,
              wrist: int, tilt: float, fz: float, lip: float, true_n: float, state: float, fb: float,
              ref: float, cmd: float) -> None:
    """A logging tick of ``PourLogger`` in one call: the torque block (n, 7) and the BioTac block
    (k, 2, 19) into their ring windows (:func:`ring_push`'s steps), then :func:`log_row`'s row
    but for the EE wrench columns (the caller writes them: the wrench needs the torque mean
    this computes). The same operations in the same order as those kernels: bit for bit."""
    _ring_push_jit(tau, tbuf, tsum, tst, tmean)
    k = bt.shape[0]
    _ring_push_jit(bt.reshape(k, bt.shape[1] * bt.shape[2]), bbuf, bsum, bst, bmean)
    row[cols[0]] = t
    for j in range(q.shape[0]):
        row[cols[1] + j] = q[j]
        row[cols[2] + j] = dq[j]
        row[cols[3] + j] = tmean[j]
    for j in range(bmean.shape[0]):
        row[cols[5] + j] = bmean[j] - bt0[j]
    row[cols[6]] = q[wrist]
    row[cols[7]] = dq[wrist]
    row[cols[8]] = tilt
    row[cols[9]] = fz
    row[cols[10]] = lip
    row[cols[11]] = true_n
    row[cols[12]] = state
    row[cols[13]] = fb
    row[cols[14]] = ref
    row[cols[15]] = cmd


def _log_tick_packed(PT: np.ndarray, tau: np.ndarray, bt: np.ndarray, buf: np.ndarray, n: int, t: float,
                     q: np.ndarray, dq: np.ndarray, bt0: np.ndarray, wrist: int, tilt: float, fz: float, lip: float,
                     true_n: float, state: float, fb: float, ref: float, cmd: float) -> None:
    """:func:`log_tick` into row ``n`` of ``buf``, with the windows' arrays and the row's column
    starts read through the table of addresses and shapes ``PT`` (``G_*``): nine arrays fewer to
    convert per call."""
    _log_tick_jit(tau, _pv2_jit(PT, G_TBUF), _pv1_jit(PT, G_TSUM), _pi1_jit(PT, G_TST), _pv1_jit(PT, G_TMEAN), bt,
                  _pv2_jit(PT, G_BBUF), _pv1_jit(PT, G_BSUM), _pi1_jit(PT, G_BST), _pv1_jit(PT, G_BMEAN), buf[n],
                  _pi1_jit(PT, G_COLS), t, q, dq, bt0, wrist, tilt, fz, lip, true_n, state, fb, ref, cmd)


(G_TBUF, G_TSUM, G_TST, G_TMEAN, G_BBUF, G_BSUM, G_BST, G_BMEAN, G_COLS) = range(9)
G_ARRAYS = 9
"""The arrays :func:`log_tick_packed` reads through its table: the torque window's ring, sum,
state and mean, the BioTac window's, the row's column starts."""


# ---------------------------------------------------- the nominal arm's kinematics (EE wrench)


@intrinsic
def _call_mj_jac(typingctx: Any, fn: Any, model: Any, data: Any, jacp: Any, jacr: Any, site: Any) -> Any:
    """Call the C function at address ``fn`` as ``void fn(void *m, void *d, double *jacp,
    double *jacr, int site)`` (MuJoCo's ``mj_jacSite``); every argument an integer."""
    if not all(isinstance(x, nt.Integer) for x in (fn, model, data, jacp, jacr, site)):
        return None

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        vp, dp, i32 = ir.IntType(8).as_pointer(), ir.DoubleType().as_pointer(), ir.IntType(32)
        f = builder.inttoptr(args[0], ir.FunctionType(ir.VoidType(), [vp, vp, dp, dp, i32]).as_pointer())
        builder.call(f, [builder.inttoptr(args[1], vp), builder.inttoptr(args[2], vp), builder.inttoptr(args[3], dp),
                         builder.inttoptr(args[4], dp), builder.trunc(args[5], i32)])
        return context.get_dummy_value()

    return nt.void(fn, model, data, jacp, jacr, site), codegen


@intrinsic
def _call_mj_chol(typingctx: Any, fn: Any, mat: Any, n: Any, mindiag: Any) -> Any:
    """Call the C function at address ``fn`` as ``int fn(double *mat, int n, double mindiag)``
    (MuJoCo's ``mju_cholFactor``) with ``mat`` a 2-D float64 array; returns the int."""
    if not (isinstance(fn, nt.Integer) and isinstance(mat, nt.Array) and isinstance(n, nt.Integer)
            and isinstance(mindiag, nt.Float)):
        return None

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        dp, i32 = ir.DoubleType().as_pointer(), ir.IntType(32)
        f = builder.inttoptr(args[0], ir.FunctionType(i32, [dp, i32, ir.DoubleType()]).as_pointer())
        arr = context.make_array(signature.args[1])(context, builder, args[1])
        r = builder.call(f, [builder.bitcast(arr.data, dp), builder.trunc(args[2], i32),
                             context.cast(builder, args[3], signature.args[3], nt.float64)])
        return builder.sext(r, ir.IntType(64))

    return nt.int64(fn, mat, n, mindiag), codegen


def _ee_kinematics(fk: int, fc: int, fj: int, fchol: int, model: int, data: int, qpos: np.ndarray,
                   qadr: np.ndarray, q: np.ndarray, jac: np.ndarray, site: int, cols: np.ndarray,
                   jjt: np.ndarray) -> int:
    """``EndEffectorWrench``'s kinematics at ``q`` in one call: ``q`` into ``qpos[qadr]``,
    MuJoCo's C ``mj_kinematics``, ``mj_comPos`` and ``mj_jacSite`` (addresses ``fk``, ``fc``,
    ``fj``; ``model``, ``data`` the structs' addresses) into ``jac`` (6, nv: translation rows,
    then rotation rows), then ``jjt = J J^T`` over the arm's columns ``cols``, each entry one
    fused multiply-add per column in column order (what numpy's matmul of a matrix with its own
    transpose computes through OpenBLAS's syrk on FMA CPUs; the caller checks that it agrees),
    factored in place by MuJoCo's C ``mju_cholFactor`` (address ``fchol``, minimum diagonal
    1e-12). Returns the factor's rank."""
    for j in range(qadr.shape[0]):
        qpos[qadr[j]] = q[j]
    _call_mj(fk, model, data)
    _call_mj(fc, model, data)
    base = jac.ctypes.data
    _call_mj_jac(fj, model, data, base, base + 3 * jac.shape[1] * 8, site)
    n = cols.shape[0]
    for i in range(6):
        for j in range(i, 6):
            acc = 0.0
            for k in range(n):
                acc = _fma(jac[i, cols[k]], jac[j, cols[k]], acc)
            jjt[i, j] = acc
            jjt[j, i] = acc
    return _call_mj_chol(fchol, jjt, 6, 1e-12)


_SIGS["ee_kinematics"] = (_ee_kinematics, (_i8(_i8, _i8, _i8, _i8, _i8, _i8, _A1, _i8[::1], _A1, _A2, _i8, _i8[::1],
                                                _A2),))

def mj_function_address(name: str) -> int | None:
    """Address of MuJoCo's C function ``name`` in the library the ``mujoco`` package loaded
    (None where it cannot be found): as :func:`mj_step_address`."""
    return _c_function("mujoco", name)


@intrinsic
def _call_dgemv(typingctx: Any, fn: Any, m: Any, n: Any, a: Any, lda: Any, x: Any, y: Any) -> Any:
    """``y = A x`` for the ``m`` x ``n`` row-major matrix at address ``a`` (row stride ``lda``
    values) and the vectors at addresses ``x`` and ``y``, through the C function at ``fn`` called
    as CBLAS's ``dgemv`` with 64-bit integers: ``fn(ColMajor, Trans, n, m, 1.0, a, lda, x, 1, 0.0,
    y, 1)``, the call numpy's matmul makes for a matrix times a vector."""
    if not all(isinstance(v, nt.Integer) for v in (fn, m, n, a, lda, x, y)):
        return None

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        i32, i64, d = ir.IntType(32), ir.IntType(64), ir.DoubleType()
        dp = d.as_pointer()
        f = builder.inttoptr(args[0], ir.FunctionType(ir.VoidType(), [i32, i32, i64, i64, d, dp, i64, dp, i64, d, dp,
                                                                      i64]).as_pointer())
        one = ir.Constant(i64, 1)
        builder.call(f, [ir.Constant(i32, 102), ir.Constant(i32, 112), args[2], args[1], ir.Constant(d, 1.0),
                         builder.inttoptr(args[3], dp), args[4], builder.inttoptr(args[5], dp), one,
                         ir.Constant(d, 0.0), builder.inttoptr(args[6], dp), one])
        return context.get_dummy_value()

    return nt.void(fn, m, n, a, lda, x, y), codegen


@intrinsic
def _call_mj_cholsolve(typingctx: Any, fn: Any, res: Any, mat: Any, vec: Any, n: Any) -> Any:
    """Call the C function at address ``fn`` as ``void fn(double *res, const double *mat, const
    double *vec, int n)`` (MuJoCo's ``mju_cholSolve``); every argument an integer."""
    if not all(isinstance(v, nt.Integer) for v in (fn, res, mat, vec, n)):
        return None

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        dp, i32 = ir.DoubleType().as_pointer(), ir.IntType(32)
        f = builder.inttoptr(args[0], ir.FunctionType(ir.VoidType(), [dp, dp, dp, i32]).as_pointer())
        builder.call(f, [builder.inttoptr(args[1], dp), builder.inttoptr(args[2], dp), builder.inttoptr(args[3], dp),
                         builder.trunc(args[4], i32)])
        return context.get_dummy_value()

    return nt.void(fn, res, mat, vec, n), codegen


def blas_dgemv_address() -> int | None:
    """Address of ``cblas_dgemv`` in the OpenBLAS that numpy itself loaded (its wheel's
    ``scipy_cblas_dgemv64_``: 64-bit integers), or None where numpy was built against another
    BLAS: the function numpy's matmul calls for a matrix times a vector, so that compiled code
    can compute the same products bit for bit (the caller still checks that it does)."""
    return _c_function("numpy", "scipy_cblas_dgemv64_")


# The arrays the logged wrench and lip height read through their table EE (made once by the
# logger from the nominal arm's EndEffectorWrench and its lip geometry), then its integers.
(E_QPOS, E_QADR, E_JAC, E_COLS, E_JJT, E_RHS, E_OUT, E_SXPOS, E_LIPK) = range(9)
E_ARRAYS = 9
(E_FK, E_FC, E_FJ, E_FCHOL, E_FSOLVE, E_FGEMV, E_MODEL, E_DATA, E_SITE, E_LIP, E_COL0, E_LDA) = range(12)
E_TAIL = 12


def _ee_pose(EE: np.ndarray, q: np.ndarray, received: float) -> tuple[int, float]:
    """The nominal arm's kinematics at ``q`` (:func:`ee_kinematics`) and the lip's height above
    the receiver's liquid surface, ``max(z_lip - (bottom + max(received, 0) / rho_g / area), 0)``
    (``received``: the weight the receiver holds [N]; ``LipHeight``'s arithmetic, Python's
    ``max`` included). Returns the factor's rank and the height."""
    e = 4 * E_ARRAYS
    rank = _ee_kinematics_jit(EE[e + E_FK], EE[e + E_FC], EE[e + E_FJ], EE[e + E_FCHOL], EE[e + E_MODEL],
                              EE[e + E_DATA], _pv1_jit(EE, E_QPOS), _pi1_jit(EE, E_QADR), q, _pv2_jit(EE, E_JAC),
                              EE[e + E_SITE], _pi1_jit(EE, E_COLS), _pv2_jit(EE, E_JJT))
    k = _pv1_jit(EE, E_LIPK)
    z = _pv2_jit(EE, E_SXPOS)[EE[e + E_LIP], 2]
    r = 0.0 if 0.0 > received else received
    h = z - (k[2] + r / k[0] / k[1])
    return rank, (0.0 if 0.0 > h else h)


def _ee_solve(EE: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """The wrench J^{+T} tau from the kinematics :func:`ee_pose` left (J J^T factored): ``J tau``
    through numpy's own BLAS call (:func:`blas_dgemv_address`), then MuJoCo's C ``mju_cholSolve``,
    ``EndEffectorWrench.wrench``'s two steps. Returns the output array (6,) of the table."""
    e = 4 * E_ARRAYS
    jac, rhs, out = _pv2_jit(EE, E_JAC), _pv1_jit(EE, E_RHS), _pv1_jit(EE, E_OUT)
    _call_dgemv(EE[e + E_FGEMV], 6, tau.shape[0], jac.ctypes.data + 8 * EE[e + E_COL0], EE[e + E_LDA],
                tau.ctypes.data, rhs.ctypes.data)
    _call_mj_cholsolve(EE[e + E_FSOLVE], out.ctypes.data, _pv2_jit(EE, E_JJT).ctypes.data, rhs.ctypes.data, 6)
    return out


def _ee_wrench(EE: np.ndarray, q: np.ndarray, tau: np.ndarray, received: float, out: np.ndarray) -> int:
    """:func:`ee_pose` then :func:`ee_solve` at ``q`` with ``tau``: ``out`` (7,) the wrench, then
    the lip height (what :func:`log_tick_ee` computes, for the logger's check against the Python
    path). Returns the rank; the wrench is left as it was below rank 6."""
    rank, h = _ee_pose_jit(EE, q, received)
    out[6] = h
    if rank < 6:
        return rank
    w = _ee_solve_jit(EE, tau)
    for j in range(6):
        out[j] = w[j]
    return rank


def _log_tick_ee(PT: np.ndarray, EE: np.ndarray, tau: np.ndarray, bt: np.ndarray, buf: np.ndarray, n: int,
                 t: float, q: np.ndarray, dq: np.ndarray, bt0: np.ndarray, ee0: np.ndarray, wrist: int, tilt: float,
                 fz: float, received: float, true_n: float, state: float, fb: float, ref: float,
                 cmd: float) -> int:
    """A logging tick with the wrench and the lip height in the same call: :func:`ee_pose` at
    ``q`` (the lip height), :func:`log_tick_packed`'s window pushes and row, then the EE wrench
    columns from the new torque mean (:func:`ee_solve`) minus their baseline ``ee0``. Returns
    the rank of J J^T; below 6 the wrench columns are left unwritten (the caller raises)."""
    rank, lip = _ee_pose_jit(EE, q, received)
    _log_tick_packed_jit(PT, tau, bt, buf, n, t, q, dq, bt0, wrist, tilt, fz, lip, true_n, state, fb, ref, cmd)
    if rank < 6:
        return rank
    w = _ee_solve_jit(EE, _pv1_jit(PT, G_TMEAN))
    row = buf[n]
    c = _pi1_jit(PT, G_COLS)[4]
    for j in range(6):
        row[c + j] = w[j] - ee0[j]
    return rank


# ------------------------------------------------------------ the world's physics tick, fused

_T27 = 134217729.0  # 2**27 + 1: Veltkamp's splitting constant


def _py_hypot(x: float, y: float) -> float:
    """``math.hypot(x, y)`` as CPython 3.10 and 3.11 compute it (their ``vector_norm``: scaling by
    a power of two, Veltkamp splitting, three compensated sums and one correction step), which
    the C library's ``hypot`` does not reproduce in the last bit. The world checks it against
    ``math.hypot`` before it uses it (``pourfeel.sim.world``)."""
    ax = abs(x)
    ay = abs(y)
    mx = 0.0
    if ax > mx:
        mx = ax
    if ay > mx:
        mx = ay
    if math.isinf(mx):
        return mx
    if math.isnan(ax) or math.isnan(ay):
        return math.nan
    if mx == 0.0:
        return mx
    _, max_e = math.frexp(mx)
    csum = 1.0
    frac1 = 0.0
    if max_e < -1023:  # subnormal: divide by the largest instead of scaling
        for v in (ax, ay):
            v = v / mx
            v = v * v
            old = csum
            csum += v
            frac1 += (old - csum) + v
        return mx * math.sqrt(csum - 1.0 + frac1)
    scale = math.ldexp(1.0, -max_e)
    frac2 = 0.0
    frac3 = 0.0
    for v in (ax, ay):
        v = v * scale
        t = v * _T27
        hi = t - (t - v)
        lo = v - hi
        v = hi * hi
        old = csum
        csum += v
        frac1 += (old - csum) + v
        v = 2.0 * hi * lo
        old = csum
        csum += v
        frac2 += (old - csum) + v
        frac3 += lo * lo
    h = math.sqrt(csum - 1.0 + (frac1 + frac2 + frac3))
    t = h * _T27
    hi = t - (t - h)
    lo = h - hi
    v = -hi * hi
    old = csum
    csum += v
    frac1 += (old - csum) + v
    v = -2.0 * hi * lo
    old = csum
    csum += v
    frac2 += (old - csum) + v
    v = -lo * lo
    old = csum
    csum += v
    frac3 += (old - csum) + v
    v = csum - 1.0 + (frac1 + frac2 + frac3)
    return (h + v / (2.0 * h)) / scale


def _py_hypot_many(x: np.ndarray, y: np.ndarray, out: np.ndarray) -> None:
    """:func:`py_hypot` of each pair (for the world's check against ``math.hypot``)."""
    for i in range(x.shape[0]):
        out[i] = _py_hypot_jit(x[i], y[i])


def _acos_many(x: np.ndarray, out: np.ndarray) -> None:
    """``math.acos`` of each element, as compiled code computes it (for the same check)."""
    for i in range(x.shape[0]):
        out[i] = math.acos(x[i])


def _matvec3_many(R: np.ndarray, f: np.ndarray, out: np.ndarray) -> None:
    """:func:`world_tick`'s 3 x 3 matrix times 3-vector for each row of ``R`` (k, 9) and ``f``
    (k, 3) (for the world's check against numpy's ``R @ f``)."""
    for k in range(R.shape[0]):
        for i in range(3):
            out[k, i] = _fma(R[k, 3 * i + 2], f[k, 2], _fma(R[k, 3 * i], f[k, 0], R[k, 3 * i + 1] * f[k, 1]))


# World tick state X, constants C and indices I (see world_tick)
(X_CMD, X_LAGGED, X_OMEGA, X_PREV, X_Q7, X_JW, X_JD, X_THETA, X_DELAY) = range(9)
"""The wrist command, its lagged value, the limited velocity, the previous tick's, the wrist target,
the previous ramp's start and delay, the tilt (out), this tick's command delay (in)."""
X_SIZE = 9
(C_LAG, C_SIGN, C_VMAX, C_AMAX, C_DT, C_KVKP, C_RIN) = range(7)
C_SIZE = 7
(I_WRIST, I_CUPSITE, I_LIPSITE, I_V7, I_LIQBODY, I_CUPBODY, I_JITTER) = range(7)
I_SIZE = 7


def _world_tick(mj_step: int, model: int, data: int, X: np.ndarray, C: np.ndarray, ix: np.ndarray,
                ctrl: np.ndarray, sens: np.ndarray, tau_adr: np.ndarray, sub: np.ndarray, w_sub: np.ndarray,
                qvel: np.ndarray, site_xmat: np.ndarray, site_xpos: np.ndarray, body_mass: np.ndarray,
                body_ipos: np.ndarray, body_inertia: np.ndarray, xfrc: np.ndarray, S: np.ndarray, K: np.ndarray,
                zh: np.ndarray, P: np.ndarray, V: np.ndarray, D: np.ndarray, ret: np.ndarray, weir: np.ndarray,
                ext: np.ndarray, CT: np.ndarray, load: np.ndarray, impact: np.ndarray, landed: np.ndarray,
                scratch: np.ndarray, out: np.ndarray) -> None:
    """``SimCell._physics_tick`` in one call, the same operations in the same order (bit for bit):
    the wrist command through the servo lag and the speed and acceleration limits (state ``X``,
    constants ``C``), its ramp over the tick (with the command's delay ``X[X_DELAY]`` [s] when
    ``ix[I_JITTER]``: :func:`pourfeel.sim.world.jittered_ramp`), the physics steps
    (:func:`substeps`, :func:`substeps_profile`), the tilt and the pour direction from the
    cup's frame (Python's ``max``/``min``, ``math.acos`` and CPython's ``math.hypot``:
    :func:`py_hypot`), :func:`liquid_step` (``S`` ... ``out`` its arguments), and the water's
    mass, centre of mass, inertia and the force it does not carry into the model (the force
    turned by the cup's frame as OpenBLAS's ``dgemv`` does it on x86-64 with FMA; the world
    checks that before it uses this). ``X[X_THETA]`` receives the tilt."""
    dt = C[C_DT]
    X[X_LAGGED] += C[C_LAG] * (C[C_SIGN] * X[X_CMD] - X[X_LAGGED])
    vmax = C[C_VMAX]
    w = X[X_LAGGED]
    w = w if not -vmax > w else -vmax  # max(w, -vmax)
    w = vmax if vmax < w else w  # min(., vmax)
    dw = C[C_AMAX] * dt
    lo = X[X_OMEGA] - dw
    hi = X[X_OMEGA] + dw
    w = lo if lo > w else w
    w = hi if hi < w else w
    X[X_OMEGA] = w
    n = sub.shape[0] - 1
    w0 = X[X_PREV]
    X[X_PREV] = w
    for j in range(sub.shape[1]):
        sub[0, j] = sub[n, j]
    h = dt / n
    kvkp = C[C_KVKP]
    q7 = X[X_Q7]
    wrist = ix[I_WRIST]
    if ix[I_JITTER]:
        delay = X[X_DELAY]
        w_prev = X[X_JW]
        d_prev = X[X_JD]
        for k in range(n):
            t = (k + 1) * h
            if t < delay:
                a = (t + dt - d_prev) / dt
                w_sub[k] = w_prev + (w0 - w_prev) * (a if a < 1.0 else 1.0)
            else:
                a = (t - delay) / dt
                w_sub[k] = w0 + (w - w0) * (a if a < 1.0 else 1.0)
        X[X_JW] = w0
        X[X_JD] = delay
        q7 = _substeps_profile_jit(mj_step, model, data, ctrl, sens, tau_adr, sub, wrist, w_sub, h, q7, kvkp)
    else:
        q7 = _substeps_jit(mj_step, model, data, ctrl, sens, tau_adr, sub, wrist, w0, (w - w0) / n, h, q7, kvkp)
    X[X_Q7] = q7
    cs = ix[I_CUPSITE]
    zc = site_xmat[cs, 8]
    cos_t = zc if zc < 1.0 else 1.0  # min(1.0, zc)
    cos_t = cos_t if cos_t > -1.0 else -1.0  # max(-1.0, .)
    theta = math.acos(cos_t)
    px = site_xmat[cs, 4]
    py = -site_xmat[cs, 1]
    nx = _py_hypot_jit(px, py)
    if nx == 0.0:
        nx = 1.0
    ls = ix[I_LIPSITE]
    _liquid_step_jit(S, K, zh, P, V, D, ret, weir, ext, CT, dt, theta, C[C_SIGN] * qvel[ix[I_V7]],
                     site_xpos[ls, 0], site_xpos[ls, 1], site_xpos[ls, 2], px / nx, py / nx, load, impact, landed,
                     scratch, out)
    X[X_THETA] = theta
    # the water's load on the cup (SimCell._set_liquid_load)
    b = ix[I_LIQBODY]
    mass = out[O_MASS]
    mass = 1e-6 if 1e-6 > mass else mass  # max(mass, 1e-6)
    body_mass[b] = mass
    body_ipos[b, 0] = out[O_COMX]
    body_ipos[b, 1] = out[O_COMY]
    body_ipos[b, 2] = out[O_COMZ]
    r = C[C_RIN]
    ii = 0.25 * mass * r * r
    body_inertia[b, 0] = ii
    body_inertia[b, 1] = ii
    body_inertia[b, 2] = 2 * ii
    fx, fy, fz = out[O_FX], out[O_FY], out[O_FZ]
    cb = ix[I_CUPBODY]
    for i in range(3):
        xfrc[cb, i] = _fma(site_xmat[cs, 3 * i + 2], fz, _fma(site_xmat[cs, 3 * i], fx, site_xmat[cs, 3 * i + 1] * fy))


_py_hypot_jit = numba.njit(cache=False, error_model="numpy")(_py_hypot)
_substeps_jit = numba.njit(cache=False, error_model="numpy")(_substeps)
_substeps_profile_jit = numba.njit(cache=False, error_model="numpy")(_substeps_profile)
_liquid_step_jit = numba.njit(cache=False, error_model="numpy")(_liquid_step)
"""Pieces of :func:`world_tick` (compiled into it)."""

_SIGS["py_hypot_many"] = (_py_hypot_many, (nt.void(_A1, _A1, _A1),))
_SIGS["acos_many"] = (_acos_many, (nt.void(_A1, _A1),))
_SIGS["matvec3_many"] = (_matvec3_many, (nt.void(_A2, _A2, _A2),))


# ------------------------------------------------------------------ the world's sensing, fused


@intrinsic
def _f8_at(typingctx: Any, addr: Any) -> Any:
    """The address ``addr`` (an integer) as a ``double *``."""
    if not isinstance(addr, nt.Integer):
        return None

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        return builder.inttoptr(args[0], ir.DoubleType().as_pointer())

    return nt.CPointer(nt.float64)(addr), codegen


@intrinsic
def _i8_at(typingctx: Any, addr: Any) -> Any:
    """The address ``addr`` (an integer) as an ``int64_t *``."""
    if not isinstance(addr, nt.Integer):
        return None

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        return builder.inttoptr(args[0], ir.IntType(64).as_pointer())

    return nt.CPointer(nt.int64)(addr), codegen


def _pv1(PT: np.ndarray, k: int) -> np.ndarray:
    return numba.carray(_f8_at(PT[4 * k]), (PT[4 * k + 1],))


def _pv2(PT: np.ndarray, k: int) -> np.ndarray:
    return numba.carray(_f8_at(PT[4 * k]), (PT[4 * k + 1], PT[4 * k + 2]))


def _pv3(PT: np.ndarray, k: int) -> np.ndarray:
    return numba.carray(_f8_at(PT[4 * k]), (PT[4 * k + 1], PT[4 * k + 2], PT[4 * k + 3]))


def _pi1(PT: np.ndarray, k: int) -> np.ndarray:
    return numba.carray(_i8_at(PT[4 * k]), (PT[4 * k + 1],))


# The arrays world_sense reads through PT (their addresses and shapes, packed once by the world:
# arrays that are made once and never replaced), then its integer flags.
(W_QPOS, W_QVEL, W_QADR, W_VADR, W_CFRC, W_SCOM, W_XANCHOR, W_XMAT, W_JID, W_BODY, W_ROOT, W_PERP, W_BEND,
 W_MS, W_INTERP, W_TAUSUB, W_TP, W_TKR, W_TE, W_TZ, W_FSTATE, W_FSCRATCH, W_FLAST, W_FOXY, W_SXMAT, W_SXPOS,
 W_XIPOS, W_XFRC, W_BMASS, W_HELD, W_HIST, W_FC, W_LOADS, W_GK, W_BQ, W_BK, W_BU, W_SLOW, W_CST, W_NS) = range(40)
W_ARRAYS = 40
(F_BEND, F_TFLAGS, F_TACTILE, F_QNOISE, F_QSTEP, F_DQNOISE, F_DQSTEP) = range(7)
F_SIZE = 7
(NS_QNOISE, NS_QSTEP, NS_DQNOISE, NS_DQSTEP, NS_MCUP, NS_DT, NS_G, NS_LOCX, NS_LOCY) = range(9)
NS_SIZE = 9


def _world_sense(rne: int, model: int, data: int, PT: np.ndarray, t0: float, t: float, ki: int, kf: float,
                 knots: np.ndarray, noise: np.ndarray, npos: int, G: np.ndarray, idx: np.ndarray, load: np.ndarray,
                 lxy: np.ndarray, rows: np.ndarray, rpos: int, bt_rows: np.ndarray, bpos: int, drift: np.ndarray,
                 zq: np.ndarray, zdq: np.ndarray, zpos: int, measure: bool, tau_t: np.ndarray, tau: np.ndarray,
                 ft: np.ndarray, ft_t: np.ndarray, bt: np.ndarray, q: np.ndarray, dq: np.ndarray) -> None:
    """``SimCell._sense`` in one call, the same operations in the same order as the kernels and
    the numpy it replaces (bit for bit): the true joint state, the bending moments (MuJoCo's C
    ``mj_rnePostConstraint`` at address ``rne``, then :func:`bending`), the 1 kHz sample times
    ``t0 + ms`` and the torque block (:func:`torque_block`, drift knots ``ki``, ``kf``, noise rows
    from ``npos``), the F/T plate's block (:func:`plate_block`, its matrix ``G`` and output rows
    ``idx``, the load ``load`` at the landing point ``lxy`` (NaN: the receiver's axis), rows from
    ``rpos``), the fingertip loads and the electrodes (:func:`held_wrench_split`,
    :func:`electrodes`, into ``bt[0]``), and with ``measure`` the measured joint state (noise rows
    ``zq[zpos]``, ``zdq[zpos]`` scaled, then the encoder steps: ``rint(x / step) * step``) in
    ``q``, ``dq``. ``PT``: the addresses and shapes of the arrays that never change (``W_*``),
    then the flags (``F_*``)."""
    fl = 4 * W_ARRAYS
    qpos = _pv1_jit(PT, W_QPOS)
    qvel = _pv1_jit(PT, W_QVEL)
    qadr = _pi1_jit(PT, W_QADR)
    vadr = _pi1_jit(PT, W_VADR)
    nj = qadr.shape[0]
    for j in range(nj):
        q[j] = qpos[qadr[j]]
        dq[j] = qvel[vadr[j]]
    bend = _pv2_jit(PT, W_BEND)
    if PT[fl + F_BEND]:
        _call_mj(rne, model, data)
        _bending_jit(_pv2_jit(PT, W_CFRC), _pv2_jit(PT, W_SCOM), _pv2_jit(PT, W_XANCHOR), _pv2_jit(PT, W_XMAT),
                     _pi1_jit(PT, W_JID), _pi1_jit(PT, W_BODY), _pi1_jit(PT, W_ROOT), _pv3_jit(PT, W_PERP), bend)
    ms = _pv1_jit(PT, W_MS)
    for s in range(ms.shape[0]):
        tau_t[s] = t0 + ms[s]
    _torque_block_jit(_pv2_jit(PT, W_INTERP), _pv2_jit(PT, W_TAUSUB), _pv2_jit(PT, W_TP), _pv1_jit(PT, W_TKR), q, dq,
                      knots, ki, kf, noise, npos, tau, _pv2_jit(PT, W_TE), _pv2_jit(PT, W_TZ), bend,
                      PT[fl + F_TFLAGS])
    NS = _pv1_jit(PT, W_NS)
    oxy = _pv2_jit(PT, W_FOXY)
    if math.isnan(lxy[0]):
        oxy[0, 0] = 0.0
        oxy[0, 1] = 0.0
    else:
        oxy[0, 0] = lxy[0] - NS[NS_LOCX]
        oxy[0, 1] = lxy[1] - NS[NS_LOCY]
    _plate_block_jit(G, _pv2_jit(PT, W_FSTATE), _pv2_jit(PT, W_FSCRATCH), load, oxy, rows, rpos, tau_t, idx, ft, ft_t,
                     _pv1_jit(PT, W_FLAST))
    if PT[fl + F_TACTILE]:
        loads = _pv1_jit(PT, W_LOADS)
        _held_wrench_split_jit(_pv2_jit(PT, W_SXMAT), _pv2_jit(PT, W_SXPOS), _pv2_jit(PT, W_XIPOS),
                               _pv2_jit(PT, W_XFRC), _pv1_jit(PT, W_BMASS), _pi1_jit(PT, W_HELD), NS[NS_MCUP],
                               NS[NS_DT], NS[NS_G], _pv1_jit(PT, W_HIST), _pv1_jit(PT, W_FC), loads)
        _electrodes_jit(loads, True, t, bt_rows, bpos, drift, _pv2_jit(PT, W_GK), _pv2_jit(PT, W_BQ),
                        _pv1_jit(PT, W_BK), _pv2_jit(PT, W_BU), _pv2_jit(PT, W_SLOW), _pv1_jit(PT, W_CST), bt[0])
    if measure:
        qn, qs, dqn, dqs = NS[NS_QNOISE], NS[NS_QSTEP], NS[NS_DQNOISE], NS[NS_DQSTEP]
        for j in range(nj):
            x = q[j]
            if PT[fl + F_QNOISE]:
                x = x + zq[zpos, j] * qn
            if PT[fl + F_QSTEP]:
                x = np.rint(x / qs) * qs
            q[j] = x
            x = dq[j]
            if PT[fl + F_DQNOISE]:
                x = x + zdq[zpos, j] * dqn
            if PT[fl + F_DQSTEP]:
                x = np.rint(x / dqs) * dqs
            dq[j] = x


# The arrays world_tick_packed reads through PT (as world_sense's W_*), then the addresses of
# mj_step, the model and the data.
(T_X, T_C, T_I, T_CTRL, T_SENS, T_TAUADR, T_SUB, T_WSUB, T_QVEL, T_SXMAT, T_SXPOS, T_BMASS, T_BIPOS, T_BINERTIA,
 T_XFRC, T_S, T_K, T_ZH, T_V, T_D, T_RET, T_WEIR, T_EXT, T_CT, T_SCRATCH, T_OUT) = range(26)
T_ARRAYS = 26


def _world_tick_packed(PT: np.ndarray, P: np.ndarray, load: np.ndarray, impact: np.ndarray,
                       landed: np.ndarray) -> None:
    """:func:`world_tick` with its fixed arrays read through the table of addresses and shapes
    ``PT`` (``T_*``; then mj_step's, the model's and the data's addresses): five arguments to
    convert per call instead of thirty-four. ``P`` (the parcels, which grow) and the load buffers
    are passed."""
    e = 4 * T_ARRAYS
    _world_tick_jit(PT[e], PT[e + 1], PT[e + 2], _pv1_jit(PT, T_X), _pv1_jit(PT, T_C), _pi1_jit(PT, T_I),
                    _pv1_jit(PT, T_CTRL), _pv1_jit(PT, T_SENS), _pi1_jit(PT, T_TAUADR), _pv2_jit(PT, T_SUB),
                    _pv1_jit(PT, T_WSUB), _pv1_jit(PT, T_QVEL), _pv2_jit(PT, T_SXMAT), _pv2_jit(PT, T_SXPOS),
                    _pv1_jit(PT, T_BMASS), _pv2_jit(PT, T_BIPOS), _pv2_jit(PT, T_BINERTIA), _pv2_jit(PT, T_XFRC),
                    _pv1_jit(PT, T_S), _pv1_jit(PT, T_K), _pv1_jit(PT, T_ZH), P, _pv2_jit(PT, T_V), _pv3_jit(PT, T_D),
                    _pv1_jit(PT, T_RET), _pv1_jit(PT, T_WEIR), _pv2_jit(PT, T_EXT), _pv1_jit(PT, T_CT), load, impact,
                    landed, _pv1_jit(PT, T_SCRATCH), _pv1_jit(PT, T_OUT))


def _rint_many(x: np.ndarray, step: float, out: np.ndarray) -> None:
    """``rint(x / step) * step`` of each element as :func:`world_sense` computes it (for the world's
    check against numpy's)."""
    for i in range(x.shape[0]):
        out[i] = np.rint(x[i] / step) * step


_pv1_jit = numba.njit(cache=False)(_pv1)
_pv2_jit = numba.njit(cache=False)(_pv2)
_pv3_jit = numba.njit(cache=False)(_pv3)
_pi1_jit = numba.njit(cache=False)(_pi1)
_bending_jit = numba.njit(cache=False, error_model="numpy")(_bending)
_torque_block_jit = numba.njit(cache=False, error_model="numpy")(_torque_block)
_plate_block_jit = numba.njit(cache=False, error_model="numpy")(_plate_block)
_held_wrench_split_jit = numba.njit(cache=False, error_model="numpy")(_held_wrench_split)
_electrodes_jit = numba.njit(cache=False, error_model="numpy")(_electrodes)
"""Pieces of :func:`world_sense` (compiled into it)."""

_A1r = nt.Array(nt.float64, 1, "C", readonly=True)
_SIGS["world_sense"] = (_world_sense, tuple(
    nt.void(_i8, _i8, _i8, _i8[::1], _f8, _f8, _i8, _f8, _A2, _A2, _i8, _A2, _i8[::1], ld, ld, _A2, _i8, _A3, _i8,
            _A2, _A2, _A2, _i8, nt.boolean, _A1, _A2, _A2, _A1, _i2[:, :, ::1], _A1, _A1) for ld in (_A1, _A1r)))
_SIGS["rint_many"] = (_rint_many, (nt.void(_A1, _f8, _A1),))
_log_tick_jit = numba.njit(cache=False, error_model="numpy")(_log_tick)
_SIGS["log_tick_packed"] = (_log_tick_packed, tuple(
    nt.void(_i8[::1], _A2, bt_t[:, :, ::1], _A2, _i8, _f8, _A1, _A1, _A1, _i8, _f8, _f8, _f8, _f8, _f8, _f8, _f8, _f8)
    for bt_t in (_i2, _f8)))
_log_tick_packed_jit = numba.njit(cache=False, error_model="numpy")(_log_tick_packed)
_ee_kinematics_jit = numba.njit(cache=False, error_model="numpy")(_ee_kinematics)
_ee_pose_jit = numba.njit(cache=False, error_model="numpy")(_ee_pose)
_ee_solve_jit = numba.njit(cache=False, error_model="numpy")(_ee_solve)
"""Pieces of :func:`ee_wrench` and :func:`log_tick_ee` (compiled into them)."""
_SIGS["ee_wrench"] = (_ee_wrench, (_i8(_i8[::1], _A1, _A1, _f8, _A1),))
_SIGS["log_tick_ee"] = (_log_tick_ee, tuple(
    _i8(_i8[::1], _i8[::1], _A2, bt_t[:, :, ::1], _A2, _i8, _f8, _A1, _A1, _A1, _A1, _i8, _f8, _f8, _f8, _f8, _f8, _f8,
        _f8, _f8) for bt_t in (_i2, _f8)))
_world_tick_jit = numba.njit(cache=False, error_model="numpy")(_world_tick)
_SIGS["world_tick_packed"] = (_world_tick_packed, (nt.void(_i8[::1], _A2, _A1, _A1, _A1),))


# ------------------------------------------------------------------------ noise block filters


def _lfilter(b: np.ndarray, a: np.ndarray, x: np.ndarray, z: np.ndarray, y: np.ndarray) -> None:
    """``scipy.signal.lfilter(b, a, x, axis=0, zi=z)`` of each column of ``x`` (n, c) into ``y``,
    the same operations in the same order as scipy's direct form II transposed loop (bit for
    bit): ``b``, ``a`` of one length L >= 2 (zero-padded), ``a[0] == 1``; ``z`` (L - 1, c) the
    delays, advanced in place (scipy's final ``zf``)."""
    L = b.shape[0]
    n = x.shape[0]
    for col in range(x.shape[1]):
        for k in range(n):
            xn = x[k, col]
            yn = z[0, col] + b[0] * xn
            for m in range(L - 2):
                z[m, col] = z[m + 1, col] + xn * b[m + 1] - yn * a[m + 1]
            z[L - 2, col] = xn * b[L - 1] - yn * a[L - 1]
            y[k, col] = yn


def _noise_block(wn: np.ndarray, scale: np.ndarray, cn: np.ndarray, drive: np.ndarray, a: np.ndarray,
                 state: np.ndarray, z: np.ndarray, out: np.ndarray) -> None:
    """A block of the torque sensors' noise, white plus coloured, into ``out`` (rows, j): the
    white normals ``wn`` (rows, j) times ``scale`` (j,), plus the sum over the components c of
    the AR(1) filter ``y[k] = a_c y[k - 1] + x[k]`` of the normals ``cn[c]`` (rows, j) times
    ``drive[c]``, in scipy's ``lfilter([1], [1, -a_c], x, zi=a_c state[c])`` operations, leaving
    each component's last output in ``state[c]`` (c, j); ``z`` (c, j) scratch. The same
    operations in the same order as ``sensors._white`` plus ``sensors._colored`` (bit for bit)."""
    rows = wn.shape[0]
    nc = cn.shape[0]
    nj = wn.shape[1]
    for c in range(nc):
        for j in range(nj):
            z[c, j] = a[c] * state[c, j]
    for k in range(rows):
        for j in range(nj):
            out[k, j] = 0.0
        for c in range(nc):
            am = -a[c]
            for j in range(nj):
                x = cn[c, k, j] * drive[c, j]
                y = z[c, j] + 1.0 * x
                z[c, j] = x * 0.0 - y * am
                state[c, j] = y
                out[k, j] = out[k, j] + y
        for j in range(nj):
            out[k, j] = wn[k, j] * scale[j] + out[k, j]


_SIGS["lfilter"] = (_lfilter, (nt.void(_A1, _A1, _A2, _A2, _A2),))
_SIGS["noise_block"] = (_noise_block, (nt.void(_A2, _A1, _A3, _A2, _A1, _A2, _A2, _A2),))

# ------------------------------------------------------------------------ normal draws


def _normals(rng: np.random.Generator, out: np.ndarray) -> None:
    """``out[:] = rng.standard_normal(out.shape[0])`` by numba's ``Generator``: numpy's ziggurat on
    the same bit generator, whose state it advances in place (the caller checks that the numbers
    and the stream's continuation are numpy's: :func:`standard_normal`)."""
    for i in range(out.shape[0]):
        out[i] = rng.standard_normal()


_SIGS["normals"] = (_normals, (nt.void(nt.NumPyRandomGeneratorType("NumPyRandomGeneratorType"), _A1),))

_NORMALS_OK: list[bool] = []


def _normals_agree() -> bool:
    """Whether :func:`normals` draws numpy's numbers here and leaves each generator where numpy's
    draw would (checked once per process on generators of every bit generator numpy ships,
    with numpy's draws before and after)."""
    try:
        fn = kernel("normals")
        for k, bg in enumerate((np.random.PCG64, np.random.PCG64DXSM, np.random.Philox, np.random.SFC64,
                                np.random.MT19937)):
            want, got = np.random.Generator(bg(k)), np.random.Generator(bg(k))
            a, b = want.standard_normal(37), got.standard_normal(37)
            x = want.standard_normal((300, 7))
            y = np.empty((300, 7))
            fn(got, y.reshape(-1))
            if not (np.array_equal(a, b) and np.array_equal(x, y)
                    and np.array_equal(want.standard_normal(64), got.standard_normal(64))
                    and np.array_equal(want.uniform(0.0, 1.0, 8), got.uniform(0.0, 1.0, 8))):
                return False
        return True
    except Exception:  # noqa: BLE001 - any failure: numpy draws
        return False


def standard_normal(rng: np.random.Generator, shape: int | tuple[int, ...]) -> np.ndarray:
    """``rng.standard_normal(shape)`` (float64, C order), the same numbers and the generator left
    in the same state, drawn by compiled code (:func:`normals`, ~3x faster than numpy's own
    loop here) where that was checked to agree in this process; numpy's draw otherwise."""
    if not _NORMALS_OK:
        _NORMALS_OK.append(_normals_agree())
    if not _NORMALS_OK[0] or type(rng) is not np.random.Generator:
        return rng.standard_normal(shape)
    out = np.empty(shape)
    kernel("normals")(rng, out.reshape(-1))
    return out


NAMES = tuple(_SIGS)
"""Every kernel of the simulator (what :func:`warm_up` builds)."""


__all__ = ["BT_K_SIZE", "LOAD_FIELDS", "NAMES", "TORQUE_CROSSTALK", "TORQUE_EXTRA", "TORQUE_HEATING",
           "TORQUE_HYSTERESIS", "TORQUE_STATE", "kernel", "mj_function_address", "notes", "standard_normal", "warm_up",
           "warmup_seconds"]
