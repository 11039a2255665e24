"""The fused training step (shuffled-row gather, forward, backward) compiled with numba.

:func:`step_kernel` gives the step compiled for one network size (the sizes are constants of the
compiled code). It walks the batch in blocks of :data:`LN` rows and holds one feature of a block
as one vector value of :data:`LN` float32 lanes (:data:`vec`, an LLVM vector the compiler keeps
in one register where the CPU has 512-bit vectors, in two or four narrower ones elsewhere):

* a block's rows are gathered feature-major, one vector gather per packed column with 32-bit
  row offsets; the cache lines of the rows :data:`PF` ahead are prefetched a couple at a time
  between the layers' arithmetic, so their misses overlap with it;
* every layer is splat-weight times feature-vector multiply-adds, the ReLUs are lane selects,
  and the gradient of the mean squared error is summed per lane in vectors on the stack (one
  per parameter); the lanes are summed once at the end of the call.

There are no threads: the step runs on the calling thread (it releases the GIL). The mathematics
is :class:`~pourfeel.estimators.engines.FastTrainer`'s (same flat parameters, same packed rows);
only the order of the float32 sums differs. Adam and the schedule stay torch's.

The machine code is kept in numba's on-disk cache, so only the first run on a machine pays the
compilation (a few seconds; :func:`warmup_seconds` says how long it took). numba's cache index is a pickle, so
the cache is only used from a folder nobody but this user can write (see :func:`cache_dir`):
``POURFEEL_CACHE_DIR``, else ``$XDG_CACHE_HOME/pourfeel``, else ``~/.cache/pourfeel``, with
the code in its ``numba/`` folder. Where that folder is not safe, the kernel is compiled in
memory every run instead (same results, a few seconds more), with one
:class:`KernelCacheWarning`; numba's own default places (the package's ``__pycache__``, a
user-wide folder) are never used.
"""

from __future__ import annotations

import os
import stat
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic, models, register_model

from pourfeel.estimators import cachedir

LN = 16
"""Rows per block: the lanes of one :data:`vec` (16 float32: one 512-bit register)."""
PF = 32
"""Rows ahead of the block whose cache lines are prefetched."""
PF_EACH = 2
"""Prefetches issued between two pieces of a block's arithmetic."""


class KernelCacheWarning(RuntimeWarning):
    """The compiled-kernel cache is not safe to load from; the kernel is compiled in memory instead."""


UnsafeCache = cachedir.UnsafeCache


# --------------------------------------------------------------------- lane vectors for numba

_F32, _F64, _I32, _I64 = ir.FloatType(), ir.DoubleType(), ir.IntType(32), ir.IntType(64)
_VEC = ir.VectorType(_F32, LN)
_VEC_I32 = ir.VectorType(_I32, LN)
_VEC_I64 = ir.VectorType(_I64, LN)


class LaneVector(types.Type):
    """numba's type of :data:`LN` float32 lanes held as one LLVM vector value."""

    def __init__(self) -> None:
        super().__init__(name=f"float32x{LN}")


vec = LaneVector()
"""The one :class:`LaneVector` type."""


@register_model(LaneVector)
class _LaneVectorModel(models.PrimitiveModel):
    def __init__(self, dmm: Any, fe_type: Any) -> None:
        super().__init__(dmm, fe_type, _VEC)


def _splat(builder: Any, x: Any, vty: Any = _VEC) -> Any:
    v = builder.insert_element(ir.Constant(vty, None), x, ir.Constant(_I32, 0))
    return builder.shuffle_vector(v, ir.Constant(vty, None), ir.Constant(_VEC_I32, [0] * LN))


_ZERO = ir.Constant(_VEC, [0.0] * LN)
_ONE = ir.Constant(_VEC, [1.0] * LN)


@intrinsic
def vsplat(typingctx: Any, x: Any) -> Any:
    """A vector with ``x`` (as float32) in every lane."""
    if not isinstance(x, types.Float | types.Integer):
        return None

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        return _splat(builder, context.cast(builder, args[0], sig.args[0], types.float32))

    return vec(x), codegen


def _lanewise(op: str) -> Any:
    @intrinsic
    def fn(typingctx: Any, a: Any, b: Any) -> Any:
        if a != vec or b != vec:
            return None

        def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
            return getattr(builder, op)(args[0], args[1])

        return vec(vec, vec), codegen

    return fn


vsub = _lanewise("fsub")
"""``vsub(a, b)``: ``a - b`` lane by lane."""
vmul = _lanewise("fmul")
"""``vmul(a, b)``: ``a * b`` lane by lane."""


@intrinsic
def vmuladd(typingctx: Any, acc: Any, a: Any, b: Any) -> Any:
    """``acc + a * b`` lane by lane, as one fused multiply-add where the CPU has one."""
    if acc != vec or a != vec or b != vec:
        return None

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_VEC, [_VEC] * 3),
                                            f"llvm.fmuladd.v{LN}f32")
        return builder.call(fn, [args[1], args[2], args[0]])

    return vec(vec, vec, vec), codegen


@intrinsic
def vwhere_pos(typingctx: Any, m: Any, a: Any) -> Any:
    """``a`` in the lanes where ``m > 0``, else 0 (``vwhere_pos(a, a)`` is the ReLU)."""
    if m != vec or a != vec:
        return None

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        return builder.select(builder.fcmp_ordered(">", args[0], _ZERO), args[1], _ZERO)

    return vec(vec, vec), codegen


@intrinsic
def vlanes_below(typingctx: Any, k: Any) -> Any:
    """1.0 in the lanes ``q < k``, else 0.0."""
    if not isinstance(k, types.Integer):
        return None

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        kk = _splat(builder, context.cast(builder, args[0], sig.args[0], types.int64), _VEC_I64)
        below = builder.icmp_signed("<", ir.Constant(_VEC_I64, list(range(LN))), kk)
        return builder.select(below, _ONE, _ZERO)

    return vec(k), codegen


@intrinsic
def vsum_into(typingctx: Any, s: Any, a: Any) -> Any:
    """``s + a[0] + a[1] + ... + a[LN-1]``, in float64, in lane order."""
    if not isinstance(s, types.Float) or a != vec:
        return None

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        acc = context.cast(builder, args[0], sig.args[0], types.float64)
        for q in range(LN):
            acc = builder.fadd(acc, builder.fpext(builder.extract_element(args[1], ir.Constant(_I32, q)), _F64))
        return acc

    return types.float64(s, vec), codegen


@intrinsic
def vsum(typingctx: Any, a: Any) -> Any:
    """``0 + a[0] + a[1] + ... + a[LN-1]``, in float32, in lane order."""
    if a != vec:
        return None

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        acc = ir.Constant(_F32, 0.0)
        for q in range(LN):
            acc = builder.fadd(acc, builder.extract_element(args[0], ir.Constant(_I32, q)))
        return acc

    return types.float32(vec), codegen


def _stack_array(item: Any, ir_item: Any) -> Any:
    @intrinsic
    def stack(typingctx: Any, size: Any) -> Any:
        if not isinstance(size, types.IntegerLiteral):
            return None
        count = ir.Constant(_I64, size.literal_value)

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            slot = cgutils.alloca_once(builder, ir_item, size=count)
            slot.align = 64  # whole cache lines; a vector load or store never splits one
            return slot

        return types.CPointer(item)(size), codegen

    return stack


stack_vec = _stack_array(vec, _VEC)
"""``stack_vec(size)``: ``size`` vectors on the compiled function's stack (``size`` a constant), indexed ``p[i]``."""
stack_i32 = _stack_array(types.int32, _I32)
"""``stack_i32(size)``: the same for int32."""
stack_i64 = _stack_array(types.int64, _I64)
"""``stack_i64(size)``: the same for int64."""


@intrinsic
def vgather(typingctx: Any, flat: Any, offp: Any, col: Any) -> Any:
    """Lane ``q``: ``flat[off[q] + col]``, as one vector gather with 32-bit offsets.

    ``flat``: 1-D float32 array; ``offp``: a :func:`stack_i32` of :data:`LN` element offsets,
    each the start of a row of ``flat``; ``col``: the column.
    """
    if not (isinstance(flat, types.Array) and flat.ndim == 1 and isinstance(col, types.Integer)):
        return None

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        arr = context.make_array(sig.args[0])(context, builder, args[0])
        offs = builder.sext(builder.load(builder.bitcast(args[1], _VEC_I32.as_pointer()), align=64), _VEC_I64)
        column = builder.gep(arr.data, [context.cast(builder, args[2], sig.args[2], types.int64)], inbounds=True)
        # ``column + offs`` as one vector GEP (a scalar base plus sign-extended 32-bit offsets), so
        # the CPU's 32-bit-offset gather is used; llvmlite's builder only makes scalar GEPs
        ptrs = ir.instructions.GEPInstr(builder.block, column, [offs], inbounds=True, name="rows",
                                        source_etype=_F32)
        ptrs.type = ir.VectorType(_F32.as_pointer(), LN)
        builder._insert(ptrs)
        mask = ir.VectorType(ir.IntType(1), LN)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_VEC, [ptrs.type, _I32, mask, _VEC]),
                                            f"llvm.masked.gather.v{LN}f32.v{LN}p0")
        return builder.call(fn, [ptrs, ir.Constant(_I32, 4), ir.Constant(mask, [1] * LN), ir.Constant(_VEC, None)])

    return vec(flat, offp, col), codegen


@intrinsic
def prefetch(typingctx: Any, flat: Any, at: Any) -> Any:
    """Hint the CPU to fetch the cache line of ``flat[at]`` (1-D float32) into its L2 cache."""
    if not (isinstance(flat, types.Array) and flat.ndim == 1 and isinstance(at, types.Integer)):
        return None

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        arr = context.make_array(sig.args[0])(context, builder, args[0])
        ptr = builder.gep(arr.data, [context.cast(builder, args[1], sig.args[1], types.int64)])
        i8p = ir.IntType(8).as_pointer()
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [i8p, _I32, _I32, _I32]),
                                            "llvm.prefetch.p0i8")
        # read, locality 2 (L2), data
        builder.call(fn, [builder.bitcast(ptr, i8p), ir.Constant(_I32, 0), ir.Constant(_I32, 2), ir.Constant(_I32, 1)])
        return context.get_dummy_value()

    return types.none(flat, at), codegen


@intrinsic
def _wide_vectors(typingctx: Any) -> Any:
    """Let the compiler use the CPU's widest vectors (512-bit where there are) in this function.

    LLVM's tuning for many AVX-512 CPUs prefers 256-bit vectors (whole programs can lose clock
    speed on wide ones) and would split every :data:`vec` in two; this kernel is all vector
    arithmetic, and wider is faster.
    """
    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        attrs = builder.function.attributes
        if isinstance(attrs, set):  # string attributes; llvmlite's add() takes only keywords
            set.add(attrs, '"prefer-vector-width"="512"')
            set.add(attrs, '"min-legal-vector-width"="512"')
        return context.get_dummy_value()

    return types.none(), codegen


# ------------------------------------------------------------------------------ the kernel


def _make_step(tact: bool, E: int, K: int, ND: int, H: int) -> Any:
    """The step for one network size, as a plain Python function for numba to compile.

    The sizes are closure constants, so numba compiles one specialised function per size (loop
    bounds and offsets known, the loops unrolled) and caches each separately.
    """
    tact, E, K, ND, H = bool(tact), int(E), int(K), int(ND), int(H)
    E1 = E + 1
    OFF_A2 = K * E1 if tact else 0
    W2E_W = 2 * K + 1 if tact else 1
    OFF_W2E = 2 * K * E1 if tact else 0
    OFF_W2D = OFF_W2E + H * W2E_W if tact else 0
    DCOL = 2 * E + 1 if tact else 0
    NDW = ND if tact else ND + 1
    OFF_W3 = OFF_W2D + H * NDW
    NP = OFF_W3 + H + 1
    YCOL = DCOL + NDW
    NCOL = YCOL + 1
    K2 = 2 * K if tact else 1
    H1 = H + 1
    LINES = (NCOL * 4 + 63) // 64  # cache lines of a row's used columns (rows start on a line)
    NPF = LN * LINES

    def _step(data: np.ndarray, idx: np.ndarray, start: int, n: int, P: np.ndarray, G: np.ndarray,
              grad: bool) -> float:  # pragma: no cover - compiled
        """Rows ``idx[start : start + n]`` of the packed ``data`` through the net with flat parameters ``P``.

        With ``grad``, writes the gradient of the mean squared error (scaled by ``2 / n``) into
        ``G``. Returns the summed squared error [target units^2]. Layout: see :class:`~pourfeel.estimators.engines.Layout`.
        """
        acc = stack_vec(NP)  # per-lane gradient sums, one vector per parameter
        xt = stack_vec(NCOL)  # the block, feature-major
        e = stack_vec(W2E_W)  # encodings and their one
        h = stack_vec(H1)  # hidden activations and their one
        M = stack_vec(H)  # gradient at the hidden pre-activations, without the output weight's factor
        off = stack_i32(LN)
        ahead = stack_i64(NPF)
        flat = data.reshape(-1)
        ROW = data.shape[1]
        _wide_vectors()
        zero = vsplat(np.float32(0.0))
        one = vsplat(np.float32(1.0))
        if grad:
            for p in range(NP):
                acc[p] = zero
        sse = 0.0
        for b0 in range(0, n, LN):
            # the lines of the rows PF ahead, prefetched a few at a time during the arithmetic
            # (a burst of misses at once would stall the core)
            n_ahead = 0
            for q in range(LN):
                j = b0 + PF + q
                if j < n:
                    row = idx[start + j] * ROW
                    for o in range(LINES):
                        ahead[n_ahead] = row + 16 * o
                        n_ahead += 1
            sent = 0
            first = idx[start + b0] * ROW
            for q in range(LN):  # a lane past the batch's end reads a real row, masked out below
                i = b0 + q
                off[q] = np.int32(idx[start + i] * ROW) if i < n else np.int32(first)
            valid = vlanes_below(n - b0)
            for c in range(NCOL):
                xt[c] = vgather(flat, off, c)
            if tact:
                for j in range(K):
                    for _ in range(PF_EACH):
                        if sent < n_ahead:
                            prefetch(flat, ahead[sent])
                            sent += 1
                    s1 = zero
                    s2 = zero
                    for c in range(E1):
                        s1 = vmuladd(s1, vsplat(P[j * E1 + c]), xt[c])
                        s2 = vmuladd(s2, vsplat(P[OFF_A2 + j * E1 + c]), xt[E + c])
                    e[j] = vwhere_pos(s1, s1)
                    e[K + j] = vwhere_pos(s2, s2)
                e[2 * K] = one
            for i in range(H):
                for _ in range(PF_EACH):
                    if sent < n_ahead:
                        prefetch(flat, ahead[sent])
                        sent += 1
                a = zero
                if tact:
                    for j in range(W2E_W):
                        a = vmuladd(a, vsplat(P[OFF_W2E + i * W2E_W + j]), e[j])
                for d in range(NDW):
                    a = vmuladd(a, vsplat(P[OFF_W2D + i * NDW + d]), xt[DCOL + d])
                h[i] = vwhere_pos(a, a)
            h[H] = one
            y = zero
            for i in range(H1):
                y = vmuladd(y, vsplat(P[OFF_W3 + i]), h[i])
            r = vmul(vsub(y, xt[YCOL]), valid)  # prediction minus target; 0 in the masked lanes
            sse = vsum_into(sse, vmul(r, r))
            if grad:
                for i in range(H1):
                    acc[OFF_W3 + i] = vmuladd(acc[OFF_W3 + i], r, h[i])
                for i in range(H):
                    M[i] = vwhere_pos(h[i], vmul(r, vsplat(P[OFF_W3 + i])))
                for i in range(H):
                    for _ in range(PF_EACH):
                        if sent < n_ahead:
                            prefetch(flat, ahead[sent])
                            sent += 1
                    m = M[i]
                    for d in range(NDW):
                        acc[OFF_W2D + i * NDW + d] = vmuladd(acc[OFF_W2D + i * NDW + d], m, xt[DCOL + d])
                    if tact:
                        for j in range(W2E_W):
                            acc[OFF_W2E + i * W2E_W + j] = vmuladd(acc[OFF_W2E + i * W2E_W + j], m, e[j])
                if tact:
                    for j in range(K2):
                        for _ in range(PF_EACH):
                            if sent < n_ahead:
                                prefetch(flat, ahead[sent])
                                sent += 1
                        a = zero
                        for i in range(H):
                            a = vmuladd(a, vsplat(P[OFF_W2E + i * W2E_W + j]), M[i])
                        de = vwhere_pos(e[j], a)
                        if j < K:
                            for c in range(E1):
                                acc[j * E1 + c] = vmuladd(acc[j * E1 + c], de, xt[c])
                        else:
                            for c in range(E1):
                                p = OFF_A2 + (j - K) * E1 + c
                                acc[p] = vmuladd(acc[p], de, xt[E + c])
            while sent < n_ahead:
                prefetch(flat, ahead[sent])
                sent += 1
        if grad:
            scale = np.float32(2.0) / np.float32(n)
            for p in range(NP):
                G[p] = vsum(acc[p]) * scale
        return sse

    return _step


_SIGNATURE = "float64(float32[:, ::1], int64[::1], int64, int64, float32[::1], float32[::1], boolean)"

# ------------------------------------------------------------------------ the cache, safely
#
# numba's cache is an index (a pickle: loading it can run code) plus object files, so pourfeel
# only points numba at a folder that nobody but this user (or root) can have written:
#
# * every folder on the way to the cache root must be writable by nobody but its owner, and
#   owned by this user or root (a sticky folder such as /tmp is fine); pourfeel's own folders
#   (the cache root and ``numba/``) must be owned by this user, are tightened to 0700, and may
#   not be symbolic links. The walk opens each folder relative to the one above (``O_NOFOLLOW``),
#   so what is checked is what is used;
# * everything already inside ``numba/`` must be a folder or regular file owned by this user and
#   not writable by group or others, and no symbolic link (a file others planted while the
#   folder was open to them is refused, not trusted because the folder is now private);
# * once ``numba/`` is private to this user, nobody else can change it between this check and
#   numba's reads.
#
# Anything unsafe means no on-disk cache for this process (compiled in memory), with one warning.

_SUB = "numba"


def _check_contents(fd: int, where: Path) -> None:
    """Everything below the open folder ``fd``: ours, not group/world-writable, no symlinks."""
    for name in os.listdir(fd):
        path = where / name
        st = os.stat(name, dir_fd=fd, follow_symlinks=False)
        if stat.S_ISLNK(st.st_mode):
            raise UnsafeCache(f"{path} is a symbolic link")
        if not (stat.S_ISDIR(st.st_mode) or stat.S_ISREG(st.st_mode)):
            raise UnsafeCache(f"{path} is neither a folder nor a regular file")
        if st.st_uid != cachedir.uid():
            raise UnsafeCache(f"{path} is owned by uid {st.st_uid}, not by this user ({cachedir.uid()})")
        if st.st_mode & 0o022:
            raise UnsafeCache(f"{path} is writable by group or others (mode {stat.S_IMODE(st.st_mode):o})")
        if stat.S_ISDIR(st.st_mode):
            sub = os.open(name, cachedir.DIR_FLAGS, dir_fd=fd)
            try:
                _check_contents(sub, path)
            finally:
                os.close(sub)


def cache_dir() -> Path:
    """The checked folder numba may cache the kernel in (see the notes above).

    Raises:
        UnsafeCache: a folder on the way, or something in it, could have been written by someone else.
    """
    if not (getattr(os, "O_NOFOLLOW", 0) and getattr(os, "O_DIRECTORY", 0) and hasattr(os, "geteuid")
            and os.open in os.supports_dir_fd):
        raise UnsafeCache("checking the cache folder needs O_NOFOLLOW and dir_fd (POSIX)")
    fd, path = cachedir.open_private_dir(_SUB)
    try:
        _check_contents(fd, path)
    finally:
        os.close(fd)
    return path


# --------------------------------------------------------------------------- the dispatcher

SizeKey = tuple[bool, int, int, int, int]
"""(tactile, electrodes, encoder width, direct features, hidden width): what a kernel is built for."""

_lock = threading.Lock()
_kernels: dict[SizeKey, Any] = {}
_warmup: dict[SizeKey, float] = {}
_notes: dict[SizeKey, str] = {}
_warned: set[str] = set()
_lock_warned = threading.Lock()
_refusals = [""]


_checked: dict[tuple[str, int], Path] = {}
"""Cache folders this process found safe, by (root, user): once ``numba/`` is private to this
user nobody else can change it, so each kernel after the first needs no walk of its contents
(24 simulator kernels: a 0.6 s walk each time), only a look that it is still ours and private."""


def _still_private(path: Path) -> bool:
    try:
        st = os.lstat(path)
    except OSError:
        return False
    return (stat.S_ISDIR(st.st_mode) and st.st_uid == cachedir.uid()
            and stat.S_IMODE(st.st_mode) & 0o077 == 0)


def usable_cache_dir() -> Path | None:
    """:func:`cache_dir` if it is safe, else None after one :class:`KernelCacheWarning` per problem."""
    key = (str(cachedir.cache_root()), cachedir.uid())
    known = _checked.get(key)
    if known is not None and _still_private(known):
        return known
    try:
        where = _checked[key] = cache_dir()
        return where
    except (UnsafeCache, OSError) as exc:
        _checked.pop(key, None)
        msg = (f"not using the training-kernel cache: {exc}; the kernel is compiled in memory for this run "
               "(same results, a few seconds more). Remove it, or set POURFEEL_CACHE_DIR to a folder only you can write")
        with _lock_warned:
            first = msg not in _warned
            _warned.add(msg)
        if first:
            warnings.warn(msg, KernelCacheWarning, stacklevel=5)
        _refusals[0] = str(exc)
        return None


def cache_in_checked_folder(disp: Any) -> Any:
    """Turn on numba's on-disk cache for dispatcher ``disp`` in the checked private folder
    (:func:`usable_cache_dir`); return that folder, or None when it is refused (``disp`` then
    compiles in memory). Used by every pourfeel kernel: the training step and the simulator's."""
    from numba.core import config as nconfig

    where = usable_cache_dir()
    if where is None:
        return None
    # numba picks the cache folder when caching is enabled: pin it to the checked one (with only
    # numba's user-provided-folder locator), whatever NUMBA_CACHE_DIR says.
    saved = (nconfig.CACHE_DIR, getattr(nconfig, "CACHE_LOCATOR_CLASSES", None))
    nconfig.CACHE_DIR = str(where)
    if saved[1] is not None:
        nconfig.CACHE_LOCATOR_CLASSES = ""
    try:
        disp.enable_caching()
    finally:
        nconfig.CACHE_DIR = saved[0]
        if saved[1] is not None:
            nconfig.CACHE_LOCATOR_CLASSES = saved[1]
    return where


def _compile(key: SizeKey) -> tuple[Any, str]:
    """A compiled dispatcher of the step for ``key``, cached in :func:`cache_dir` when that is safe."""
    disp = numba.njit(nogil=True, cache=False, boundscheck=False, error_model="numpy")(_make_step(*key))
    where = cache_in_checked_folder(disp)
    disp.compile(_SIGNATURE)  # loaded from the cache when it is there, else compiled and saved
    if where is None:
        return disp, f"numba kernel compiled in memory; cache refused: {_refusals[0]}"
    return disp, f"numba kernel, cached in {where}"


def step_kernel(key: SizeKey) -> Any:
    """The compiled step for network size ``key`` (compiled, or loaded from the cache, on first use).

    Call signature ``(data, idx, start, n, P, G, grad) -> summed squared error`` with ``data``
    float32 ``(rows, columns)`` C-contiguous, ``idx`` int64, ``P`` and ``G`` float32; it
    releases the GIL.
    """
    with _lock:
        fn = _kernels.get(key)
        if fn is None:
            t0 = time.perf_counter()
            fn, _notes[key] = _compile(key)
            _warmup[key] = time.perf_counter() - t0
            _kernels[key] = fn
        return fn


def warmup_seconds(key: SizeKey) -> float:
    """Seconds the kernel for ``key`` took to get ready in this process (compile or cache load)."""
    return _warmup.get(key, 0.0)


def kernel_note(key: SizeKey) -> str:
    """Where the kernel for ``key`` came from (cache folder, or why it was compiled in memory)."""
    return _notes.get(key, "not built yet")


def reset() -> None:
    """Forget this process's kernels (the next :func:`step_kernel` loads or compiles them again)."""
    with _lock:
        _kernels.clear()
        _warmup.clear()
        _notes.clear()
