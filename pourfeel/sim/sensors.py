"""The arm's joint torque sensors (1 kHz) and the receiver's force/torque plate (200 Hz).

Both turn the world's *true* physical quantities into what the instruments report. The
estimators assume ideal sensors (the *nominal* model); the errors drawn here are the *truth*
they do not know about.

Randomness comes from two places, on purpose:

* ``params.unit_seed`` fixes the errors of one physical instrument (the torque sensors' gain
  errors and ripple phases; from a stream of its own, their thermal coefficients and bending
  cross-talk): they are the same in every trial of a world, so a learned estimator can partly
  learn them, as it could on a real robot.
* the ``rng`` passed to the constructor draws what changes from trial to trial (offsets, drift,
  noise; the coloured noise from a stream of its own, so switching it on leaves the white noise
  as it was). The same ``rng`` seed and the same calls give bit-identical readings.

Noise is drawn in blocks of a few seconds and handed out in order, so the readings do not
depend on how the caller splits time into blocks (the drift is evaluated once per call, see
:meth:`JointTorqueSensors.measure`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from pourfeel.config import Params, param
from pourfeel.errors import PourfeelError
from pourfeel.robot.base import N_JOINTS
from pourfeel.sim import kernels


def _signal():  # noqa: ANN202 - the module
    """``scipy.signal``, imported on first use: it takes ~0.7 s (it imports ``scipy.stats``), which a
    process that only configures a world or drives a campaign's workers never needs."""
    import scipy.signal

    return scipy.signal


def _linalg():  # noqa: ANN202 - the module
    """``scipy.linalg``, imported on first use (as :func:`_signal`)."""
    import scipy.linalg

    return scipy.linalg


N_LARGE_JOINTS = 4
"""Joints 1-4 carry the large actuator (Gen3 39 N m, FR3 87 N m), joints 5-7 the small one (9 / 12 N m)."""

_NOISE_BLOCK_S = 4.0
"""Seconds of noise drawn at once: one draw per 400 control ticks keeps the per-tick cost tiny."""

_WALK_KNOT_S = 0.1
"""Spacing of the random-walk drift knots [s]; the walk is linear between them."""

_INV_KNOT = 1.0 / _WALK_KNOT_S
_WALK_HORIZON_S = 60.0
"""Drift knots drawn up front [s]; longer runs extend the walk from the same generator."""

HYSTERESIS_OPERATORS = 4
"""Play operators in the hysteresis (widths span, span/2, span/4, span/8, equal weights)."""

_XUNIT_TAG = 0x48595354
"""Keeps the per-unit draws of the hysteresis-era terms (thermal, cross-talk) apart from the older ones."""

SAMPLE_S = 1e-3
"""Spacing of the torque samples [s] (1 kHz): the thermal state and the coloured noise advance by it."""

RIPPLE_HARMONICS = (1, 2)
"""Low harmonics of the output angle [cycles/rev] in the torque ripple (see TorqueSensorParams)."""

FT_INPUT_RATE_HZ = 1000.0
"""Rate of the true load fed to the plate [Hz] (the world's 1 ms physics step)."""


class SensorInputError(PourfeelError):
    """A sensor model was fed arrays of the wrong shape or inconsistent times."""


def _per_joint(pair: tuple[float, float]) -> np.ndarray:
    """(large, small) -> (7,): joints 1-4 get the first value, joints 5-7 the second."""
    return np.array([pair[0]] * N_LARGE_JOINTS + [pair[1]] * (N_JOINTS - N_LARGE_JOINTS))


class RowStream:
    """Pre-drawn rows (noise plus any slow trend folded in) handed out in order.

    ``draw(k0)`` returns the next block of rows, starting at row index ``k0`` of the stream; the
    stream is the concatenation of the blocks, so ``take(10)`` twice gives exactly what
    ``take(20)`` once would: readings do not depend on the caller's block size. Drawing a few
    seconds at once keeps the per-tick cost to one slice.
    """

    __slots__ = ("_draw", "_buf", "_pos", "_next", "_offset")

    def __init__(self, draw: Callable[[int], np.ndarray]) -> None:
        self._draw = draw
        self._offset: np.ndarray | float = 0.0
        self._buf = draw(0)
        self._next = self._buf.shape[0]
        self._pos = 0

    def take(self, n: int) -> np.ndarray:
        """The next ``n`` rows, shape (n, ...). A view of consumed rows: the caller may keep it."""
        pos = self._pos
        end = pos + n
        if end <= self._buf.shape[0]:
            self._pos = end
            return self._buf[pos:end]
        parts = [self._buf[pos:]]
        have = parts[0].shape[0]
        while have < n:
            block = self._draw(self._next) + self._offset
            self._next += block.shape[0]
            parts.append(block)
            have += block.shape[0]
        self._buf = np.concatenate(parts)
        self._pos = n
        return self._buf[:n]

    def shift(self, delta: np.ndarray) -> None:
        """Add ``delta`` to every row not yet taken (and to all rows drawn later)."""
        self._buf[self._pos:] += delta
        self._offset = self._offset + delta


def _white(rng: np.random.Generator, scale: np.ndarray, rows: int) -> Callable[[int], np.ndarray]:
    """Block drawer for white noise with per-element std ``scale``."""
    scale = np.asarray(scale, dtype=float)

    def draw(_k0: int) -> np.ndarray:
        return rng.standard_normal((rows, *scale.shape)) * scale

    return draw


_FILTER_OK: dict[tuple, bool] = {}


def _block_filter(b: np.ndarray, a: np.ndarray) -> Callable[[np.ndarray, np.ndarray, np.ndarray], None] | None:
    """``f(x, z, y)``: ``scipy.signal.lfilter(b, a, x, axis=0, zi=z)`` of a block ``x`` (n, c) into
    ``y`` with the delays ``z`` advanced in place, compiled (:func:`pourfeel.sim.kernels.lfilter`,
    ~10x faster than scipy's on these blocks); None where it would not give scipy's numbers bit
    for bit (checked once per process and filter on a random block), or ``a[0] != 1``."""
    L = max(len(a), len(b))
    bb, aa = np.zeros(L), np.zeros(L)
    bb[:len(b)], aa[:len(a)] = b, a
    if L < 2 or aa[0] != 1.0:
        return None
    key = (tuple(bb.tolist()), tuple(aa.tolist()))
    kern = kernels.kernel("lfilter")
    if key not in _FILTER_OK:
        rng = np.random.default_rng(0x1F)
        x = rng.standard_normal((512, 3))
        z0 = rng.standard_normal((L - 1, 3))
        want, zf = _signal().lfilter(b, a, x, axis=0, zi=z0)
        z, y = z0.copy(), np.empty_like(x)
        kern(bb, aa, x, z, y)
        _FILTER_OK[key] = bool(np.array_equal(y, want) and np.array_equal(z, zf))
    if not _FILTER_OK[key]:
        return None

    def f(x: np.ndarray, z: np.ndarray, y: np.ndarray) -> None:
        kern(bb, aa, x, z, y)

    return f


@functools.cache
def _fused_noise_ok() -> bool:
    """Whether :func:`_white_colored_draw` gives the numpy and scipy drawers' numbers bit for
    bit here (checked once per process on small blocks)."""
    try:
        sc, sd, tt = np.array([0.08, 0.03]), np.array([0.01, 0.004]), (0.01, 0.1, 1.0)
        ref_w, ref_c = _white(np.random.default_rng(1), sc, 64), _colored(np.random.default_rng(2), sd, tt, 64)
        got = _white_colored_draw(np.random.default_rng(1), sc, np.random.default_rng(2), sd, tt, 64)
        return all(np.array_equal(got(k), ref_w(k) + ref_c(k)) for k in (0, 64, 128))
    except Exception:  # noqa: BLE001 - any failure: the numpy and scipy drawers
        return False


def _white_colored(white_rng: np.random.Generator, scale: np.ndarray, colored_rng: np.random.Generator,
                   std: np.ndarray, taus: tuple[float, ...], rows: int) -> Callable[[int], np.ndarray] | None:
    """Block drawer for ``_white(white_rng, scale, rows)(k0) + _colored(colored_rng, std, taus,
    rows)(k0)`` in one compiled pass (:func:`pourfeel.sim.kernels.noise_block`: the same numbers
    from the same draws, without numpy's temporaries); None where it would not give the numpy and
    scipy drawers' numbers bit for bit here (checked once per process on small blocks) or for
    noise of more than one axis. Draws the coloured noise's start now, as ``_colored`` does."""
    scale = np.asarray(scale, dtype=float)
    if scale.ndim != 1:
        return None
    if not _fused_noise_ok():
        return None
    return _white_colored_draw(white_rng, scale, colored_rng, std, taus, rows)


def _white_colored_draw(white_rng: np.random.Generator, scale: np.ndarray, colored_rng: np.random.Generator,
                        std: np.ndarray, taus: tuple[float, ...], rows: int) -> Callable[[int], np.ndarray]:
    scale = np.ascontiguousarray(scale, dtype=float)
    a = np.exp(-SAMPLE_S / np.asarray(taus, dtype=float))
    sig = np.asarray(std, dtype=float) / math.sqrt(len(taus))
    state = np.ascontiguousarray(colored_rng.standard_normal((len(taus), *sig.shape)) * sig)
    drive = np.ascontiguousarray(sig * np.sqrt(1.0 - a * a)[:, None])
    z = np.zeros(state.shape)
    kern = kernels.kernel("noise_block")
    shape = (rows, *sig.shape)

    def draw(_k0: int) -> np.ndarray:
        wn = kernels.standard_normal(white_rng, shape)
        cn = kernels.standard_normal(colored_rng, (len(taus), *shape))  # the components' draws, in order
        out = np.empty(shape)
        kern(wn, scale, cn, drive, a, state, z, out)
        return out

    return draw


def _colored(rng: np.random.Generator, std: np.ndarray, taus: tuple[float, ...],
             rows: int) -> Callable[[int], np.ndarray]:
    """Block drawer for the sum of ``len(taus)`` AR(1) processes per element, each of variance
    ``std**2 / len(taus)`` and time constant ``tau`` [s] at the 1 kHz sample rate. Each starts
    from a stationary draw and continues across blocks (the filter state is carried), so the
    stream is one process however it is cut."""
    a = np.exp(-SAMPLE_S / np.asarray(taus, dtype=float))
    sig = np.asarray(std, dtype=float) / math.sqrt(len(taus))
    state = rng.standard_normal((len(taus), *sig.shape)) * sig
    drive = sig * np.sqrt(1.0 - a * a)[:, None]

    filters = [_block_filter(np.array([1.0, 0.0]), np.array([1.0, -a[c]])) for c in range(len(taus))]

    def draw(_k0: int) -> np.ndarray:
        out = np.zeros((rows, *sig.shape))
        for c in range(len(taus)):
            w = rng.standard_normal((rows, *sig.shape)) * drive[c]
            if filters[c] is not None and w.ndim == 2:
                y = np.empty_like(w)
                filters[c](w, np.ascontiguousarray((a[c] * state[c])[None]), y)
            else:
                y, _ = _signal().lfilter([1.0], [1.0, -a[c]], w, axis=0, zi=(a[c] * state[c])[None])
            state[c] = y[-1]
            out += y
        return out

    return draw


# --------------------------------------------------------------------------------------------
# Joint torque sensors
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TorqueSensorParams(Params):
    """Error model of the Gen3's seven joint torque sensors (1 kHz, output-side strain gauges).

    The world's ``[torque_sensors]`` (the Gen3's); the FR3's magnitudes are
    :class:`~pourfeel.sim.arms.fr3.Fr3TorqueSensorParams` (``[arm.fr3_torque_sensors]``), same model.

    Pairs are (large actuator J1-4, small actuator J5-7). Kinova publishes no resolution or
    accuracy figure (hardware-facts.md §2), so every default below is a physically reasoned
    guess, sized so that the *unlearnable* errors (noise, per-trial offsets, drift) move the
    Analytical Fz baseline by a few ml over a pour while the *repeatable* ones (gain, ripple
    vs joint angle, friction vs joint velocity) are things a learned model can partly absorb.
    Rough scale: 0.03 N m at J2/J4 (lever ~0.5 m) is ~0.06 N ~ 6 ml of end-effector Fz.

    A second group, all off (magnitude 0) by default, holds errors that the joint state does not
    determine: hysteresis (the load's path), the gauges' temperature (their motor's losses and the
    arm's warm-up over a campaign), coloured noise and cross-talk from the bending moments. Their
    ``source`` texts give a proposed magnitude; ``benchmarks/bench_torque_errors.py`` measures what
    each does to the Analytical Fz over a pour.
    """

    unit_seed: int = param(
        7, lo=0, doc="which physical arm: seeds the repeatable per-unit errors (gains, ripple phases)",
        source="design: per-unit errors must stay fixed across trials of one world",
    )
    noise_std_nm: tuple[float, float] = param(
        (0.08, 0.03), lo=0.0, hi=2.0, unit="N m",
        doc="white noise per 1 kHz sample (large, small)",
        source="guess: ~0.2-0.3 % of rated torque (39 / 9 N m) for a strain-gauge joint sensor at "
        "1 kHz bandwidth; a 100 ms window mean leaves 0.008 / 0.003 N m",
    )
    offset_std_nm: tuple[float, float] = param(
        (0.5, 0.2), lo=0.0, hi=10.0, unit="N m",
        doc="per-trial zero offset, std (large, small); removed by the 1 s baseline",
        source="Kinova: offsets drift and need re-zeroing in candle pose (hardware-facts §2)",
    )
    drift_rate_std_nmps: tuple[float, float] = param(
        (5.0e-4, 2.0e-4), lo=0.0, hi=0.1, unit="N m/s",
        doc="per-trial linear drift rate, std (large, small): thermal warm-up of gauges",
        source="guess: 0.0125 / 0.005 N m over a 25 s pour, ~2.5 ml of Fz at J2/J4 levers; calibrated: halved "
        "from (1e-3, 4e-4) with the walk, so that the offline MSEs match the paper's (docs/calibration.md)",
    )
    drift_walk_nm_per_rts: tuple[float, float] = param(
        (1.0e-3, 5.0e-4), lo=0.0, hi=0.1, unit="N m/sqrt(s)",
        doc="random-walk drift diffusion (large, small)",
        source="guess: 0.005 / 0.0025 N m rms after 25 s, same order as the linear drift; calibrated: halved "
        "from (2e-3, 1e-3) (docs/calibration.md)",
    )
    gain_error_std: tuple[float, float] = param(
        (0.015, 0.015), lo=0.0, hi=0.1, unit="1",
        doc="per-joint gain error, std of (measured/true - 1), fixed per unit (large, small)",
        source="assumption: ~1-2 % calibration error, typical of strain-gauge joint torque sensors",
    )
    ripple_amp_nm: tuple[float, float] = param(
        (0.03, 0.02), lo=0.0, hi=1.0, unit="N m",
        doc="amplitude of each low harmonic (1 and 2 cycles per output rev) of the joint angle "
        "(large, small); random phase fixed per unit",
        source="Kinova: 'bending induced torque measures' (hardware-facts §2): cross-talk of the "
        "bending moment into the gauges rotates with the joint (1/rev), flexspline ovality (2/rev)",
    )
    gear_ripple_amp_nm: tuple[float, float] = param(
        (0.02, 0.01), lo=0.0, hi=1.0, unit="N m",
        doc="strain-wave gear ripple at 2 x gear_ratio cycles per output rev (large, small)",
        source="strain-wave gearing ripples at 2 cycles per wave-generator rev",
    )
    gear_ratio: float = param(
        100.0, lo=1.0, hi=1000.0, unit="1",
        doc="actuator gear ratio (sets the gear-ripple spatial frequency)",
        source="NOT published (hardware-facts §1.3); 100:1 is typical of harmonic drives this size",
    )
    friction_coulomb_nm: tuple[float, float] = param(
        (0.04, 0.02), lo=0.0, hi=5.0, unit="N m",
        doc="Coulomb friction between sensor and link, seen only in the reading (large, small)",
        source="guess: output bearing / seal / cable drag downstream of the gauges, a small "
        "fraction of the gear friction (which sits upstream and is not measured): ~0.2 % of "
        "the rated 9 N m on the small actuators",
    )
    friction_viscous_nms: tuple[float, float] = param(
        (0.04, 0.02), lo=0.0, hi=5.0, unit="N m s/rad",
        doc="viscous friction between sensor and link (large, small)",
        source="guess: seal/grease drag, ~0.002-0.02 N m at pouring wrist speeds",
    )
    friction_smooth_radps: float = param(
        0.01, lo=1e-5, hi=1.0, unit="rad/s",
        doc="velocity scale of the tanh that smooths Coulomb friction through zero",
        source="numerical: smooth below the ~0.05 rad/s slowest pouring wrist speeds",
    )
    # -- errors the joint state does not determine (0 switches each off) ---------------------
    hysteresis_width_nm: tuple[float, float] = param(
        (0.015, 0.005), lo=0.0, hi=1.0, unit="N m",
        doc="hysteresis: falling minus rising reading at the same true torque once the load has swung "
        "by 2 x hysteresis_span_nm or more (large, small); 0: off",
        source="guess: strain-gauge torque sensing in strain-wave-geared joints shows hysteresis of order "
        "0.5-2 % of the load change (flexspline friction, adhesive creep); no Kinova figure "
        "(hardware-facts §2). Default, switched on by the calibration (docs/calibration.md), (0.015, 0.005): 1.5 % of the span; a monotonic pour "
        "leaves up to half of it, ~3 ml of Fz over a 25 s pour (benchmarks/bench_torque_errors.py)",
    )
    hysteresis_span_nm: tuple[float, float] = param(
        (1.0, 0.3), lo=1e-6, hi=50.0, unit="N m",
        doc="load swing over which the hysteresis loop opens (widths of the four play operators: "
        "span, span/2, span/4, span/8)",
        source="assumption: the loop opens over the ~1 N m (J1-4) / ~0.3 N m (J5-7) swing a pour's water "
        "puts on the joints; with equal weights on halving widths the loop grows about in proportion "
        "to the swing below it",
    )
    thermal_coeff_std_nm_per_k: tuple[float, float] = param(
        (0.015, 0.004), lo=0.0, hi=0.5, unit="N m/K",
        doc="zero drift per kelvin of gauge temperature, std across units, fixed per unit (large, small); "
        "the gauge warms with its motor's losses and with the arm's warm-up; 0: off",
        source="guess: ~0.02 % of the 39 / 9 N m range per K, a temperature-compensated bridge's residual; "
        "the Kortex API reports temperature_motor per actuator (hardware-facts §2-3), so the warming is "
        "real but its effect on the gauge is not published. Default, switched on by the calibration (docs/calibration.md), (0.015, 0.004) (~0.04 % of the "
        "range per K): ~2 ml of Fz from the motor heating over a 25 s pour, ~0.2 ml from the warm-up "
        "(benchmarks/bench_torque_errors.py)",
    )
    thermal_rise_k_per_nm2: tuple[float, float] = param(
        (0.025, 0.4), lo=0.0, hi=100.0, unit="K/(N m)^2",
        doc="steady-state gauge warming per squared joint torque (motor I^2 R losses; the motor torque is "
        "the joint torque over the gear ratio) (large, small)",
        source="guess: ~10 K at 20 N m (J1-4) and at 5 N m (J5-7) held continuously",
    )
    thermal_time_s: float = param(
        120.0, lo=1.0, hi=36000.0, unit="s",
        doc="time constant of the gauge's warming by its motor (first order)",
        source="guess: the gauge sits on the flexspline a few cm from the windings; heat reaches it in minutes. "
        "The load heating starts cold at the first sample (the arm comes from the rest pose, where "
        "gravity loads the joints little)",
    )
    warmup_rise_k: tuple[float, float] = param(
        (10.0, 6.0), lo=0.0, hi=100.0, unit="K",
        doc="gauge warming of the arm's own warm-up since power-on, at equilibrium (large, small)",
        source="guess: idle actuators (drives, brakes released, electronics) warm their housings by ~5-10 K",
    )
    warmup_time_s: float = param(
        1800.0, lo=1.0, hi=86400.0, unit="s", doc="time constant of the arm's warm-up since power-on",
        source="guess: a ~8 kg arm's housings settle thermally within about an hour",
    )
    session_start_s: float = param(
        0.0, lo=0.0, hi=1e10, unit="s",
        doc="how long the arm has been powered when the trial starts (the warm-up's clock); a campaign "
        "sets it to trial index x trial_cycle_s",
        source="design: a deterministic function of the trial, so that parallel workers give the same data",
    )
    trial_cycle_s: float = param(
        90.0, lo=1.0, hi=3600.0, unit="s", doc="nominal time from one campaign trial's start to the next's",
        source="guess: ~40 s logged (1 s baseline, a pour of up to ~30 s, 4 s tail) plus transfers, "
        "weighing and refilling the source by hand",
    )
    colored_noise_std_nm: tuple[float, float] = param(
        (0.01, 0.004), lo=0.0, hi=1.0, unit="N m",
        doc="std of the coloured (correlated) noise, split equally in variance over three first-order "
        "(AR(1)) components with the time constants colored_noise_time_s (large, small); 0: off",
        source="guess: amplifier 1/f noise, EMI from the drives and cable flexing are correlated over ms to s, "
        "so a 100 ms mean does not average them down. Default, switched on by the calibration (docs/calibration.md), (0.01, 0.004): a 100 ms mean "
        "keeps 0.008 / 0.003 N m, as much as the white noise's, but correlated over seconds",
    )
    colored_noise_time_s: tuple[float, float, float] = param(
        (0.01, 0.1, 1.0), lo=1e-3, hi=100.0, unit="s",
        doc="time constants of the three coloured-noise components",
        source="assumption: one per decade from 10 ms to 1 s approximates a 1/f spectrum over the band a "
        "pour's 100 ms windows and seconds-long estimates see",
    )
    crosstalk_std: tuple[float, float] = param(
        (0.005, 0.005), lo=0.0, hi=0.1, unit="1",
        doc="fraction of each bending moment about the two axes perpendicular to the joint axis that the "
        "gauge reads as torque, std across units, fixed per unit (large, small); 0: off",
        source="Kinova: the sensors are designed against 'bending induced torque measures' (hardware-facts "
        "§2), i.e. a residual exists; guess: 0.5 % of the bending moment. Default, switched on by the calibration (docs/calibration.md), (0.005, 0.005): "
        "~2 ml of Fz over a 25 s pour as the arm tilts and the water leaves (benchmarks/bench_torque_errors.py)",
    )

    @classmethod
    def ideal(cls, **overrides: object) -> TorqueSensorParams:
        """Every error switched off: ``measure`` returns ``tau_true`` unchanged."""
        zero = (0.0, 0.0)
        base = cls(
            noise_std_nm=zero, offset_std_nm=zero, drift_rate_std_nmps=zero,
            drift_walk_nm_per_rts=zero, gain_error_std=zero, ripple_amp_nm=zero,
            gear_ripple_amp_nm=zero, friction_coulomb_nm=zero, friction_viscous_nms=zero,
            hysteresis_width_nm=zero, thermal_coeff_std_nm_per_k=zero, colored_noise_std_nm=zero,
            crosstalk_std=zero,
        )
        return replace(base, **overrides) if overrides else base


@dataclass(frozen=True, eq=False)
class TorqueSensorTruth:
    """The errors of one sensor set in one trial (what the estimators do not know).

    Attributes:
        gain: measured/true torque ratio per joint, shape (7,) (per unit).
        offset_nm: zero offset [N m], shape (7,) (per trial).
        drift_rate_nmps: linear drift rate [N m/s], shape (7,) (per trial).
        ripple_phase_rad: phase of each ripple harmonic, shape (7, 3): 1/rev, 2/rev, gear
            (per unit).
    """

    gain: np.ndarray
    offset_nm: np.ndarray
    drift_rate_nmps: np.ndarray
    ripple_phase_rad: np.ndarray
    thermal_coeff_nm_per_k: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(N_JOINTS))
    """zero drift per kelvin of gauge temperature [N m/K], shape (7,) (per unit)."""
    crosstalk: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((N_JOINTS, 2)))
    """fraction of the bending moments (about the two perpendicular axes) read, shape (7, 2) (per unit)."""


class JointTorqueSensors:
    """Seven joint torque sensors at 1 kHz.

    reading = gain * tau_true + offset + drift(t) + ripple(q) + friction(dq) + noise, where

    * ``gain`` (per unit) is 1 + N(0, gain_error_std), clipped at 3 sigma;
    * ``offset`` (per trial) is N(0, offset_std);
    * ``drift(t)`` = rate * t + random walk, rate ~ N(0, drift_rate_std) per trial, the walk
      linear between knots every 0.1 s; t is the absolute world time [s] (drift starts at t=0);
    * ``ripple(q)`` = sum over k in (1, 2, 2 * gear_ratio) of A_k sin(k q + phi_k) with the
      phases fixed per unit: a repeatable function of the joint angle;
    * ``friction(dq)`` = Fc tanh(dq / v_s) + b dq: torque the actuator spends on friction between
      its torque sensor and the link (output bearing, seals, cable wrap). Neither the world's
      rigid-body dynamics nor the estimators' nominal model contain it, so it exists only in the
      reading. It has the sign of the joint velocity (the actuator pushes against it);
    * ``noise`` is white, N(0, noise_std) per sample.

    Errors the joint state does not determine (on in the calibrated default world, 0 switches each
    off; see :class:`TorqueSensorParams`):

    * ``hysteresis``: ``a * sum_k (y_k - tau)`` over four play (backlash) operators ``y_k`` of the
      true torque, full widths S, S/2, S/4, S/8 (S = hysteresis_span_nm), each starting centred on
      the first sample; ``a`` makes the falling-minus-rising difference after a swing of 2 S or
      more equal to hysteresis_width_nm (the reading lags the load: low while it rises, high while
      it falls);
    * ``thermal``: ``c * (theta(t) + W (1 - exp(-(s0 + t) / tau_w)))``: ``c`` per unit (N(0,
      thermal_coeff_std)); ``theta`` the gauge's warming by its motor, first order with time
      constant thermal_time_s toward thermal_rise * tau^2 (I^2 R), 0 at the first sample; the
      second part the arm's warm-up since power-on, s0 = session_start_s (folded into the drift
      knots);
    * ``coloured noise``: three AR(1) components (time constants colored_noise_time_s), started
      stationary, drawn with the white noise in the same blocks;
    * ``cross-talk``: ``X . bend``: the bending moments about the two axes perpendicular to the joint
      axis (``bend``, (7, 2), passed per block by the world), times per-unit fractions
      X ~ N(0, crosstalk_std).

    Signs follow the joint axes of the model (the world's MuJoCo convention). Time must be >= 0.

    Cost: with ``q``, ``dq`` of shape (7,) (the fast path) the per-block terms (offset, drift,
    ripple, friction) come from one product with a matrix tiled to the block, so a 10 ms block
    costs about ten small numpy calls and none of them broadcasts.
    """

    def __init__(self, params: TorqueSensorParams, rng: np.random.Generator) -> None:
        self.params = params
        p = params
        unit = np.random.default_rng(p.unit_seed)
        noise_rng, drift_rng, trial_rng, extra_rng = rng.spawn(4)  # the first three as before

        g_std = _per_joint(p.gain_error_std)
        gain = 1.0 + np.clip(unit.standard_normal(N_JOINTS), -3.0, 3.0) * g_std
        phase = unit.uniform(0.0, 2.0 * math.pi, size=(N_JOINTS, 3))
        offset = trial_rng.standard_normal(N_JOINTS) * _per_joint(p.offset_std_nm)
        rate = trial_rng.standard_normal(N_JOINTS) * _per_joint(p.drift_rate_std_nmps)
        xunit = np.random.default_rng([p.unit_seed, _XUNIT_TAG])
        thermal_c = xunit.standard_normal(N_JOINTS) * _per_joint(p.thermal_coeff_std_nm_per_k)
        crosstalk = xunit.standard_normal((N_JOINTS, 2)) * _per_joint(p.crosstalk_std)[:, None]
        self.truth = TorqueSensorTruth(gain=gain, offset_nm=offset, drift_rate_nmps=rate,
                                       ripple_phase_rad=phase, thermal_coeff_nm_per_k=thermal_c,
                                       crosstalk=crosstalk)
        self._warmup = thermal_c * _per_joint(p.warmup_rise_k)
        self._setup_extra(p, thermal_c, crosstalk)

        # Drift knots every 0.1 s hold offset + rate * t_i + walk_i, so linear interpolation
        # between them is exact for the linear part.
        self._walk_step = _per_joint(p.drift_walk_nm_per_rts) * math.sqrt(_WALK_KNOT_S)
        self._drift_rng = drift_rng
        self._walk = np.zeros((1, N_JOINTS))
        self._extend_walk()

        amp = np.stack([_per_joint(p.ripple_amp_nm), _per_joint(p.ripple_amp_nm),
                        _per_joint(p.gear_ripple_amp_nm)], axis=1)  # (7, 3)
        self._ripple_amp = amp
        self._ripple_k = np.array([*RIPPLE_HARMONICS, 2.0 * p.gear_ratio])
        self._ripple_phase = phase
        self._fc = _per_joint(p.friction_coulomb_nm)
        self._fv = _per_joint(p.friction_viscous_nms)
        self._inv_vs = 1.0 / p.friction_smooth_radps

        # Per-joint constants of the compiled block (see pourfeel.sim.kernels.torque_block):
        # gain, ripple amplitudes and phases, Coulomb and viscous friction; harmonics and 1 / v_s.
        self._P = np.ascontiguousarray(np.column_stack([gain, amp, phase, self._fc, self._fv]))
        self._kr = np.array([*self._ripple_k, self._inv_vs])
        self._knot = -1
        self._eye: dict[int, np.ndarray] = {}
        self._kernel = kernels.kernel("torque_block")

        noise = _per_joint(p.noise_std_nm)
        rows = int(_NOISE_BLOCK_S * 1000)
        self._colored_std = _per_joint(p.colored_noise_std_nm)
        both = np.any(noise > 0.0) and np.any(self._colored_std > 0.0)
        white = _white(noise_rng, noise, rows) if np.any(noise > 0.0) and not both else None
        colored = (_colored(extra_rng, self._colored_std, p.colored_noise_time_s, rows)
                   if np.any(self._colored_std > 0.0) and not both else None)
        if both:
            fused = _white_colored(noise_rng, noise, extra_rng, self._colored_std, p.colored_noise_time_s, rows)
            if fused is not None:
                draw = fused
            else:  # the numpy and scipy drawers (made here: the coloured one draws its start now)
                white = _white(noise_rng, noise, rows)
                colored = _colored(extra_rng, self._colored_std, p.colored_noise_time_s, rows)

                def draw(k0: int) -> np.ndarray:
                    return white(k0) + colored(k0)
        else:
            draw = white or colored
        self._noise = RowStream(draw) if draw is not None else None
        self._noise_white_std = noise

    def _setup_extra(self, p: TorqueSensorParams, thermal_c: np.ndarray, crosstalk: np.ndarray) -> None:
        """Constants and state of the hysteresis, motor heating and cross-talk (kernel layout)."""
        k = HYSTERESIS_OPERATORS
        span = _per_joint(p.hysteresis_span_nm)
        width = _per_joint(p.hysteresis_width_nm)
        half = 0.5 * span[:, None] * 0.5 ** np.arange(k)  # half-widths of the play operators
        decay = math.exp(-SAMPLE_S / p.thermal_time_s)
        rise = _per_joint(p.thermal_rise_k_per_nm2)
        E = np.zeros((N_JOINTS, kernels.TORQUE_EXTRA))
        E[:, :k] = half
        E[:, k] = width / (2.0 * half.sum(axis=1))
        E[:, k + 1] = decay
        E[:, k + 2] = (1.0 - decay) * rise
        E[:, k + 3] = thermal_c
        E[:, k + 4:k + 6] = crosstalk
        self._E = np.ascontiguousarray(E)
        self._Z = np.zeros((N_JOINTS, kernels.TORQUE_STATE))
        self._flags = ((kernels.TORQUE_HYSTERESIS if np.any(width > 0.0) else 0)
                       | (kernels.TORQUE_HEATING if np.any(thermal_c * rise != 0.0) else 0)
                       | (kernels.TORQUE_CROSSTALK if np.any(crosstalk != 0.0) else 0))
        self._no_bend = np.zeros((N_JOINTS, 2))
        self._extra_kernel = kernels.kernel("torque_extra") if self._flags else None

    @property
    def uses_bending(self) -> bool:
        """Whether the readings depend on the bending moments (the world computes them only then)."""
        return bool(self._flags & kernels.TORQUE_CROSSTALK)

    def heating_k(self) -> np.ndarray:
        """The gauges' present warming by their motors [K], shape (7,) (0 before the first sample)."""
        return self._Z[:, HYSTERESIS_OPERATORS].copy()

    def warmup_k(self, t: float) -> np.ndarray:
        """The gauges' warming by the arm's warm-up at world time ``t`` [s] [K], shape (7,)."""
        p = self.params
        return _per_joint(p.warmup_rise_k) * -math.expm1(-(p.session_start_s + t) / p.warmup_time_s)

    def noise_mean_std(self, n: int) -> np.ndarray:
        """Std of the mean of ``n`` consecutive noise samples (white plus coloured) [N m], shape (7,):
        the model's own prediction, e.g. for a 100 ms window (``n = 100``)."""
        var = self._noise_white_std ** 2 / n
        if np.any(self._colored_std > 0.0):
            m = np.arange(1, n)
            for tau in self.params.colored_noise_time_s:
                a = math.exp(-SAMPLE_S / tau)
                rho = (n + 2.0 * np.sum((n - m) * a ** m)) / (n * n)
                var = var + self._colored_std ** 2 / len(self.params.colored_noise_time_s) * rho
        return np.sqrt(var)

    # -- pieces, also used by tests -----------------------------------------------------------

    def _extend_walk(self) -> None:
        n = int(_WALK_HORIZON_S / _WALK_KNOT_S)
        steps = kernels.standard_normal(self._drift_rng, (n, N_JOINTS)) * self._walk_step
        self._walk = np.concatenate([self._walk, self._walk[-1] + np.cumsum(steps, axis=0)])
        t_knot = np.arange(self._walk.shape[0])[:, None] * _WALK_KNOT_S
        self._knots = self.truth.offset_nm + self.truth.drift_rate_nmps * t_knot + self._walk
        if np.any(self._warmup != 0.0):  # the arm's warm-up since power-on, c * W * (1 - exp(-t_on / tau_w))
            p = self.params
            self._knots = self._knots + self._warmup * -np.expm1(-(p.session_start_s + t_knot) / p.warmup_time_s)

    def _locate(self, t: float) -> tuple[int, float]:
        if not t >= 0.0:
            raise SensorInputError(f"torque sensor time must be >= 0 s, got {t}")
        x = t * _INV_KNOT
        i = int(x)
        while i + 1 >= self._knots.shape[0]:
            self._extend_walk()
        return i, x - i

    def drift(self, t: float) -> np.ndarray:
        """Offset plus drift of each joint at time ``t`` [s] [N m], shape (7,)."""
        i, f = self._locate(t)
        k = self._knots
        return k[i] + f * (k[i + 1] - k[i])

    def ripple(self, q: np.ndarray) -> np.ndarray:
        """Angle-dependent ripple [N m] for joint angles ``q`` [rad], shape (7,) or (n, 7)."""
        s = np.sin(q[..., None] * self._ripple_k + self._ripple_phase)
        return (s * self._ripple_amp).sum(axis=-1)

    def friction(self, dq: np.ndarray) -> np.ndarray:
        """Friction torque seen by the sensor [N m] at joint velocities ``dq`` [rad/s]."""
        return self._fc * np.tanh(dq * self._inv_vs) + self._fv * dq

    # -- the reading ---------------------------------------------------------------------------

    def measure(self, t: np.ndarray, tau_true: np.ndarray, q: np.ndarray,
                dq: np.ndarray, bend: np.ndarray | None = None) -> np.ndarray:
        """Readings for one block of 1 kHz samples.

        Args:
            t: sample times [s], shape (n,), >= 0.
            tau_true: true joint torques [N m], shape (n, 7).
            q: joint angles [rad], shape (7,) (held for the block) or (n, 7).
            dq: joint velocities [rad/s], shape (7,) or (n, 7).
            bend: bending moments at the joints about the two axes perpendicular to each joint
                axis [N m], shape (7, 2), held for the block (read only with cross-talk on;
                ``None``: zero).

        Returns:
            Measured torques [N m], shape (n, 7), a new array.

        Offset and drift are evaluated once, at the block's mid time: the drift moves
        < 1e-4 N m within a 10 ms block, far below the noise.
        """
        n = t.shape[0]
        if tau_true.shape != (n, N_JOINTS) or n == 0:
            raise SensorInputError(
                f"tau_true must have shape (n, {N_JOINTS}) with n = len(t) >= 1, got "
                f"{tau_true.shape} for {n} times")
        tm = 0.5 * (float(t[0]) + float(t[-1]))
        x = tm * _INV_KNOT
        i = int(x)
        if i != self._knot or not tm >= 0.0:
            i, _ = self._locate(tm)
            self._knot = i
        f = x - i
        bend = self._bend(bend)
        if q.shape == (N_JOINTS,) and dq.shape == (N_JOINTS,):
            eye = self._eye.get(n)
            if eye is None:  # an identity interpolation passes tau_true through exactly
                eye = self._eye[n] = np.eye(n)
            return self._block(eye, np.ascontiguousarray(tau_true, dtype=float),
                               np.ascontiguousarray(q, dtype=float), np.ascontiguousarray(dq, dtype=float), i, f,
                               bend)
        elif q.shape in ((N_JOINTS,), (n, N_JOINTS)) and dq.shape in ((N_JOINTS,), (n, N_JOINTS)):
            k = self._knots
            out = tau_true * self.truth.gain
            out += k[i] + f * (k[i + 1] - k[i]) + self.ripple(q) + self.friction(dq)
            if self._flags:
                self._extra_kernel(np.ascontiguousarray(tau_true, dtype=float), self._E, self._Z, bend,
                                   self._flags, out)
        else:
            raise SensorInputError(
                f"q and dq must have shape (7,) or ({n}, 7), got {q.shape} and {dq.shape}")
        noise = self._noise
        if noise is not None:
            pos = noise._pos  # inlined fast path of RowStream.take (a method call costs ~0.5 us)
            if pos + n <= noise._buf.shape[0]:
                noise._pos = pos + n
                out += noise._buf[pos:pos + n]
            else:
                out += noise.take(n)
        return out

    def measure_interpolated(self, t: np.ndarray, weights: np.ndarray, tau_steps: np.ndarray,
                             q: np.ndarray, dq: np.ndarray, bend: np.ndarray | None = None) -> np.ndarray:
        """:meth:`measure` of ``tau_true = weights @ tau_steps`` (the world's physics steps'
        torques, ``tau_steps`` (k, 7), interpolated to the samples by ``weights`` (n, k)), with
        ``q``, ``dq`` (7,) and ``bend`` (7, 2) held for the block; the product is part of the kernel."""
        tm = 0.5 * (float(t[0]) + float(t[-1]))
        x = tm * _INV_KNOT
        i = int(x)
        if i != self._knot or not tm >= 0.0:
            i, _ = self._locate(tm)
            self._knot = i
        return self._block(weights, tau_steps, q, dq, i, x - i, self._no_bend if bend is None else self._bend(bend))

    def _bend(self, bend: np.ndarray | None) -> np.ndarray:
        if bend is None:
            return self._no_bend
        if np.shape(bend) != (N_JOINTS, 2):
            raise SensorInputError(f"bend must have shape ({N_JOINTS}, 2) (two bending moments per joint), "
                                   f"got {np.shape(bend)}")
        return np.ascontiguousarray(bend, dtype=float)

    def _block(self, w: np.ndarray, tau: np.ndarray, q: np.ndarray, dq: np.ndarray, i: int,
               f: float, bend: np.ndarray) -> np.ndarray:
        n = w.shape[0]
        out = np.empty((n, N_JOINTS))
        noise = self._noise
        if noise is None:
            buf, pos = self._no_noise(n), 0
        else:
            pos = noise._pos  # inlined fast path of RowStream.take (a method call costs ~0.5 us)
            buf = noise._buf
            if pos + n <= buf.shape[0]:
                noise._pos = pos + n
            else:
                buf, pos = noise.take(n), 0
        self._kernel(w, tau, self._P, self._kr, q, dq, self._knots, i, f, buf, pos, out, self._E, self._Z, bend,
                     self._flags)
        return out

    def _no_noise(self, n: int) -> np.ndarray:
        z = self._eye.get(-n)
        if z is None:
            z = self._eye[-n] = np.zeros((n, N_JOINTS))
        return z


# --------------------------------------------------------------------------------------------
# Receiver force/torque plate
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FTPlateParams(Params):
    """The receiver's ATI Axia80-M8 F/T sensor: internal low-pass, 200 Hz output, noise, drift.

    The Axia80-M8 ranges and resolution were NOT found (hardware-facts §6); noise and drift are
    reasoned guesses sized so that the plate is a good but imperfect ground truth.
    """

    cutoff_hz: float = param(
        1.3, lo=0.05, hi=200.0, unit="Hz", doc="-3 dB cutoff of the internal low-pass",
        source="paper §III-B: 'low pass filter with a cutoff frequency of 1.3Hz'",
    )
    filter_order: int = param(
        2, choices=(1, 2, 3, 4), doc="order of the internal Butterworth low-pass",
        source="not stated (ATI table values not captured, hardware-facts §6); 2nd order chosen",
    )
    output_rate_hz: float = param(
        200.0, choices=(100.0, 125.0, 200.0, 250.0, 500.0, 1000.0), unit="Hz",
        doc="output (network) rate; must divide the 1 kHz internal rate",
        source="paper §III-B: 'We configure the force sensor to publish at 200Hz'",
    )
    noise_force_n: float = param(
        0.01, lo=0.0, hi=1.0, unit="N",
        doc="noise std of each force channel at the output, after the internal filter",
        source="guess: ~1 ml of water; the white noise fed to the filter is scaled to give this",
    )
    noise_torque_nm: float = param(
        5e-4, lo=0.0, hi=0.1, unit="N m",
        doc="noise std of each torque channel at the output, after the internal filter",
        source="guess: force noise times a ~5 cm gauge radius",
    )
    drift_rate_std_nps: float = param(
        5e-4, lo=0.0, hi=0.1, unit="N/s",
        doc="per-trial linear drift rate of each force channel since tare, std",
        source="guess: ~1 ml over a 25 s pour (thermal)",
    )
    drift_rate_std_nmps: float = param(
        2e-5, lo=0.0, hi=0.01, unit="N m/s",
        doc="per-trial linear drift rate of each torque channel since tare, std",
        source="guess: force drift times a ~5 cm gauge radius",
    )

    @classmethod
    def ideal(cls, **overrides: object) -> FTPlateParams:
        """No noise and no drift; the internal low-pass stays."""
        base = cls(noise_force_n=0.0, noise_torque_nm=0.0, drift_rate_std_nps=0.0,
                   drift_rate_std_nmps=0.0)
        return replace(base, **overrides) if overrides else base


@dataclass(frozen=True, eq=False)
class LowPass:
    """The plate's internal discrete low-pass at 1 kHz, as a transfer function and state space.

    ``x[k+1] = A x[k] + B u[k]``, ``y[k] = C x[k] + D u[k]``; ``b``, ``a`` the same filter as
    polynomial coefficients (scipy.signal convention). ``noise_gain`` is the output std for a
    unit-variance white input.
    """

    b: np.ndarray
    a: np.ndarray
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: float
    noise_gain: float

    @classmethod
    def butterworth(cls, order: int, cutoff_hz: float, fs_hz: float = FT_INPUT_RATE_HZ) -> LowPass:
        """Digital Butterworth (bilinear with pre-warping: exactly -3 dB at ``cutoff_hz``)."""
        if not 0.0 < cutoff_hz < 0.5 * fs_hz:
            raise SensorInputError(
                f"cutoff {cutoff_hz} Hz must lie in (0, {0.5 * fs_hz}) Hz for a {fs_hz} Hz filter")
        b, a = _signal().butter(order, cutoff_hz, btype="low", fs=fs_hz)
        A, B, C, D = _signal().tf2ss(b, a)
        P = _linalg().solve_discrete_lyapunov(A, B @ B.T)
        gain = math.sqrt(float((C @ P @ C.T)[0, 0] + D[0, 0] ** 2))
        return cls(b=b, a=a, A=A, B=B[:, 0], C=C[0], D=float(D[0, 0]), noise_gain=gain)

    def block_matrix(self, n: int, out_idx: np.ndarray) -> np.ndarray:
        """Matrix G that advances the filter over a block of ``n`` inputs in one product.

        With Z = [x0 (s rows); u (n rows)] (columns are channels), ``G @ Z`` stacks the outputs
        y[j] for j in ``out_idx`` (m rows) over the state after the block (s rows).
        """
        s = self.A.shape[0]
        powers = [np.eye(s)]
        for _ in range(n):
            powers.append(self.A @ powers[-1])
        m = len(out_idx)
        G = np.zeros((m + s, s + n))
        for r, j in enumerate(out_idx):
            G[r, :s] = self.C @ powers[j]
            for i in range(j):
                G[r, s + i] = self.C @ powers[j - 1 - i] @ self.B
            G[r, s + j] = self.D
        G[m:, :s] = powers[n]
        for i in range(n):
            G[m:, s + i] = powers[n - 1 - i] @ self.B
        return G


class _PlateBlock:
    """The precomputed matrix and output rows for one block length and output phase."""

    __slots__ = ("G", "idx", "m")

    def __init__(self, lowpass: LowPass, n: int, idx: np.ndarray) -> None:
        # the state columns and the input columns of G (only Fz, Tx, Ty carry signal)
        self.G = np.ascontiguousarray(lowpass.block_matrix(n, idx))
        self.idx = np.ascontiguousarray(idx, dtype=np.int64)
        self.m = int(idx.shape[0])


@functools.lru_cache(maxsize=64)
def _plate_block(lowpass: LowPass, n: int, first: int, decim: int) -> _PlateBlock:
    """The block of ``n`` inputs with outputs from row ``first`` every ``decim``, made once per
    filter and shape (its arrays are only read)."""
    return _PlateBlock(lowpass, n, np.arange(first, n, decim))


@functools.lru_cache(maxsize=16)
def _butterworth(order: int, cutoff_hz: float) -> LowPass:
    """:meth:`LowPass.butterworth` at the plate's input rate, designed once per (order, cutoff)
    (its arrays are only read)."""
    return LowPass.butterworth(order, cutoff_hz)


class ForceTorquePlate:
    """F/T plate under the receiving container (ATI Axia80-M8).

    Frame: plate centre, x and y horizontal (the world's base-frame axes), z up. The reported
    wrench is the plate's *support* on what sits on it: Fz = +W for a weight W [N] on the plate
    (positive for weight, as the logger's ``ft_fz`` expects), Tx = +y W, Ty = -x W for a load at
    (x, y) [m] from the centre, Fx = Fy = Tz = 0 apart from noise and drift.

    Inside, every channel runs through a digital Butterworth low-pass at the 1 kHz input rate
    (:class:`LowPass`). White noise enters *before* the filter, so the output noise is
    low-passed as on the instrument; its input std is scaled so that the output std equals the
    params. Drift (linear in the plate's own sample clock) is added after the filter. Every 5th
    input sample (200 Hz) is reported, at that sample's time.

    Cost: noise and drift are pre-filtered a few seconds at a time; a block of n inputs costs
    one compiled (m + s) x (s + n) product on the three loaded channels
    (``LowPass.block_matrix``, :func:`pourfeel.sim.kernels.plate_block`).
    """

    def __init__(self, params: FTPlateParams, rng: np.random.Generator) -> None:
        self.params = params
        p = params
        noise_rng, trial_rng = rng.spawn(2)
        self.filter = _butterworth(p.filter_order, p.cutoff_hz)
        self._s = self.filter.A.shape[0]
        self._decim = round(FT_INPUT_RATE_HZ / p.output_rate_hz)
        rate_std = np.array([p.drift_rate_std_nps] * 3 + [p.drift_rate_std_nmps] * 3)
        self.drift_rate = trial_rng.standard_normal(6) * rate_std
        """Per-trial drift rate of (Fx, Fy, Fz [N/s], Tx, Ty, Tz [N m/s]), shape (6,)."""
        out_std = np.array([p.noise_force_n] * 3 + [p.noise_torque_nm] * 3)
        in_std = out_std / self.filter.noise_gain
        n_in = int(_NOISE_BLOCK_S * FT_INPUT_RATE_HZ) // self._decim * self._decim
        n_out = n_in // self._decim
        zi = np.zeros((max(len(self.filter.a), len(self.filter.b)) - 1, 6))
        out_dt = self._decim / FT_INPUT_RATE_HZ
        has_noise = bool(np.any(out_std > 0.0))
        fast = _block_filter(self.filter.b, self.filter.a)

        def draw(k0: int) -> np.ndarray:
            # Output row k is the filter output after input sample (k + 1) * decim - 1; the
            # noise is filtered continuously across blocks (zi carries the filter state).
            nonlocal zi
            rows = np.multiply.outer((k0 + 1 + np.arange(n_out)) * out_dt, self.drift_rate)
            if has_noise:
                w = kernels.standard_normal(noise_rng, (n_in, 6)) * in_std
                if fast is not None:
                    y = np.empty_like(w)
                    fast(w, zi, y)  # zi advanced in place
                else:
                    y, zi = _signal().lfilter(self.filter.b, self.filter.a, w, axis=0, zi=zi)
                rows += y[self._decim - 1::self._decim]
            return rows

        self._rows = RowStream(draw)
        self._k = 0
        self._blocks: dict[tuple[int, int], _PlateBlock] = {}
        # the filter state of the loaded channels (Fz, Tx, Ty), and scratch for the kernel
        self._state = np.zeros((self._s, 3))
        self._scratch = np.zeros((self._s, 3))
        self._last = np.zeros(6)
        self._has_output = False
        self._oxy = np.zeros((1, 2))
        self._kernel = kernels.kernel("plate_block")

    def _block(self, n: int) -> _PlateBlock:
        key = (n, self._k % self._decim)
        blk = self._blocks.get(key)
        if blk is None:
            first = (self._decim - 1 - key[1]) % self._decim
            blk = _plate_block(self.filter, n, first, self._decim)
            self._blocks[key] = blk
        return blk

    def measure(self, t: np.ndarray, load_n: np.ndarray,
                load_xy_m: np.ndarray | tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        """Feed one block of the true load and get the samples the plate output meanwhile.

        Args:
            t: input sample times [s], shape (n,), 1 ms apart.
            load_n: true vertical load on the plate [N] at those times, shape (n,): weight of
                the received liquid plus the stream's impact (the empty receiver is tared).
            load_xy_m: the load's horizontal offset from the plate centre [m], shape (2,) (held
                for the block) or (n, 2).

        Returns:
            ``(ft_t, ft)``: output times [s], shape (m,), and samples (Fx, Fy, Fz [N], Tx, Ty,
            Tz [N m]), shape (m, 6); m = 2 for a 10 ms block. Both are new arrays.
        """
        n = t.shape[0]
        if load_n.shape != (n,):
            raise SensorInputError(f"load_n must have shape ({n},) to match t, got {load_n.shape}")
        blk = self._block(n)
        if type(load_xy_m) is tuple or np.shape(load_xy_m) == (2,):
            oxy = self._oxy
            oxy[0, 0] = load_xy_m[0]
            oxy[0, 1] = load_xy_m[1]
        elif np.shape(load_xy_m) == (n, 2):
            oxy = np.ascontiguousarray(load_xy_m, dtype=float)
        else:
            raise SensorInputError(
                f"load_xy_m must have shape (2,) or ({n}, 2), got {np.shape(load_xy_m)}")
        self._k += n
        stream, m = self._rows, blk.m
        pos = stream._pos  # inlined fast path of RowStream.take
        buf = stream._buf
        if pos + m <= buf.shape[0]:
            stream._pos = pos + m
        else:
            buf, pos = stream.take(m), 0
        out = np.empty((m, 6))
        out_t = np.empty(m)
        self._kernel(blk.G, self._state, self._scratch, np.ascontiguousarray(load_n, dtype=float), oxy, buf, pos,
                     np.ascontiguousarray(t, dtype=float), blk.idx, out, out_t, self._last)
        if m:
            self._has_output = True
        return out_t, out

    def tare(self) -> None:
        """Zero every channel at the latest reading (what the sensor's bias command does)."""
        if self._has_output:
            self._rows.shift(-self._last)

    def step_response(self, duration_s: float = 3.0,
                      amplitude_n: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free Fz response to a load step at t = 0, at the output rate.

        Returns ``(t [s], fz [N])``, shapes (m,); the step is applied from the first input
        sample, which is taken at t = 0.
        """
        n = int(round(duration_s * FT_INPUT_RATE_HZ))
        y = _signal().lfilter(self.filter.b, self.filter.a, np.full(n, amplitude_n))
        idx = np.arange(self._decim - 1, n, self._decim)
        return idx / FT_INPUT_RATE_HZ, y[idx]

    def frequency_response(self, f_hz: np.ndarray) -> np.ndarray:
        """Gain |H(f)| of the internal low-pass at frequencies ``f_hz`` [Hz]."""
        _, h = _signal().freqz(self.filter.b, self.filter.a, worN=np.asarray(f_hz, float),
                                  fs=FT_INPUT_RATE_HZ)
        return np.abs(h)


class PlateRecorder:
    """Records what a :class:`ForceTorquePlate` is fed (the true 1 ms load) and what it outputs
    (Fz at 200 Hz) while it is used, for lag and fidelity studies. ``stop()`` unhooks it."""

    def __init__(self, plate: ForceTorquePlate) -> None:
        self._plate = plate
        self._measure = plate.measure
        self._rows: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

        def measure(t, load_n, load_xy_m):  # noqa: ANN001, ANN202 - same signature as measure
            ft_t, ft = self._measure(t, load_n, load_xy_m)
            self._rows.append((np.array(t), np.array(load_n), ft_t, ft[:, 2].copy()))
            return ft_t, ft

        plate.measure = measure  # type: ignore[method-assign]

    def stop(self) -> None:
        """Restore the plate's own ``measure``."""
        self._plate.measure = self._measure  # type: ignore[method-assign]

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(load_t [s], load [N], ft_t [s], fz [N])`` over everything recorded so far."""
        if not self._rows:
            return tuple(np.zeros(0) for _ in range(4))  # type: ignore[return-value]
        return tuple(np.concatenate(c) for c in zip(*self._rows, strict=True))  # type: ignore[return-value]

