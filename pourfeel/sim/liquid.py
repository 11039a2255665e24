"""Where every drop of water is: in the held source container, in the stream, received, or spilled.

One :meth:`Liquid.step` per control tick (10 ms) advances:

1. **Slosh** (first mode, equivalent pendulum). The free surface's tilt in the container frame is
   ``theta_s = theta + beta``: ``beta = 0`` is a still surface, level in the world. ``beta``
   obeys the pendulum driven by the lateral acceleration ``a`` of the pendulum hinge (a point of
   the container, so the wrist's tilt acceleration about an axis below the hinge excites it, as
   does the arm carrying the cup), damped relative to the container::

       beta'' + 2 zeta w (beta' + theta') + w^2 beta = -a / l,      l = g / w^2.

   A second, identical mode ``beta_y`` swings across the tilt plane. The hinge velocity is
   differenced from the lip positions the world passes in, and each tick is integrated exactly
   (piecewise-constant hinge velocity: a velocity change is an impulse at the tick boundary).
   ``w`` is the textbook cylinder mode ``w^2 = (g xi / R) tanh(xi h / R)``, ``xi = 1.8412``, on
   the equivalent cylinder of the current liquid body (``R`` half the surface's length along the
   tilt plane, ``h`` the volume over the surface area; upright this is the cup's own ``R`` and
   fill depth). Its participating mass and pendulum length follow the equivalent-pendulum model.
2. **Head and outflow**. The head ``h_L`` above the lip is where a plane at tilt ``theta_s``
   holding the current volume lies above the lip (``V - V_ret(theta_s) = int A_s dh``, from the
   container's tables). Water leaves over the lip only above a wetting head ``h_w`` (surface
   tension pins the meniscus), with the weir law on the effective head ``h_L - h_w``:
   ``q = c int_0^{h} W(z) sqrt(2 g (h - z)) dz``, evaluated at mid-tick (midpoint in tilt and in
   volume).
3. **Stream**. Each tick's outflow is a parcel released uniformly over the tick at the lip, with
   the lip's velocity plus a horizontal exit speed ``k sqrt(2 g h)`` along the pour direction
   (``k`` = ``exit_speed_factor``: 0.68 for the nappe's momentum-weighted mean, 1 for its top). It
   falls ballistically to the receiver's current liquid surface and lands, spread over one tick,
   inside (received) or outside (spilled) the receiver's inner radius.
4. **Receiver load** at 1 ms resolution: weight of what has landed plus the stream's vertical
   momentum flux ``rho Q v_z`` while it lands. In a steady stream the impact replaces the
   weight still in the air (liquid-models.md 2.5); starts and stops give the transients.
5. **The water in the source, for the wrist.** Its mass, and its COM in the container frame:
   in the tilt plane the exact centroid of the body under a flat surface at ``theta_s`` (so
   the slosh moves it; for small ``beta`` this equals the pendulum's ``(m1/m) l beta`` to
   1.2 %), across it the pendulum's ``(m1/m) l beta_y``. ``source_force_c`` adds what a rigid
   body at that COM misses: the sloshing mass's own acceleration ``-m1 l beta''`` and the jet's
   reaction ``-rho q v_exit`` along the surface tangent.

Returned arrays are fresh, except the load arrays and the NaN landing point of a tick in which
nothing lands, which are shared read-only arrays (do not write into them).

Bookkeeping is in volumes [m^3] of water (mass = :data:`~pourfeel.units.WATER_DENSITY` x volume):
``source + in_flight + received + spilled == initial`` to rounding (~1e-15 relative per tick).

Conventions: world frame z up; container frame and tilt as in :mod:`pourfeel.sim.container`
(world up in the container frame is ``(-sin theta, 0, cos theta)``); ``pour_dir_w`` is the
horizontal unit vector along which the lip points (the container's ``x`` axis projected on the
horizontal). The container is assumed to tilt in the vertical plane containing ``pour_dir_w``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pourfeel.config import Params, param
from pourfeel.errors import ConfigError
from pourfeel.sim import kernels
from pourfeel.sim.container import Container
from pourfeel.units import GRAVITY, WATER_DENSITY

XI_1 = 1.8412
"""First root of J1' (first antisymmetric slosh mode of a circular cylinder)."""

_RHO = WATER_DENSITY
_G = GRAVITY
_EMPTY_M3 = 1e-12
"""Below this volume [m^3] the source is treated as empty for slosh (1 nl)."""
_MAX_SPEED = 3.0
"""Lip or hinge speeds above this [m/s] between two calls are kinematic jumps, not motion (the
Gen3's end effector moves at most ~0.5 m/s): they excite no slosh and give the stream no speed."""
_MAX_SPEED2 = _MAX_SPEED * _MAX_SPEED
_MIN_AREA = 1e-8
"""Floor on the free-surface area [m^2] (a nearly empty cup's surface shrinks to a point)."""


@dataclass(frozen=True)
class LiquidParams(Params):
    """Physics of the water: outflow, slosh, wetting, and the receiver-load sampling."""

    discharge_coefficient: float = param(
        0.6,
        lo=0.2,
        hi=1.0,
        unit="1",
        doc="weir discharge coefficient c multiplying the ideal lip flow",
        source="sharp-crested weir; Rehbock C_d ~ 0.602 + 0.083 h/P (reference/liquid-models.md 2.1)",
    )
    slosh_damping_ratio: float = param(
        0.03,
        lo=0.001,
        hi=0.5,
        unit="1",
        doc="damping ratio zeta of the first slosh mode",
        source=(
            "laminar wall boundary layer alone gives ~0.79 sqrt(nu / sqrt(g R^3)) ~ 0.005 for "
            "water in a 4 cm radius cup (Mikishev-Dorozhkin / Stephens, NASA SP-106); contact-"
            "line hysteresis and the meniscus in small plastic cups raise it several-fold: "
            "0.02-0.05 is the usual range, 0.03 the middle"
        ),
    )
    wetting_head_m: float = param(
        0.0007,
        lo=0.0,
        hi=0.003,
        unit="m",
        doc="head above the lip held back by surface tension before water leaves (and lost from the weir head)",
        source=(
            "water pins at a sharp rim and stands proud of it by up to about the capillary "
            "length sqrt(sigma / rho g) = 2.7 mm; a once-wetted pouring lip releases far "
            "earlier: 0.5-1 mm"
        ),
    )
    exit_speed_factor: float = param(
        0.68,
        lo=0.0,
        hi=1.0,
        unit="1",
        doc="horizontal exit speed of the stream as a fraction of sqrt(2 g (h_L - h_w))",
        source=(
            "momentum-flux-weighted mean of sqrt(2 g (h - z)) over a circular-lip nappe at small "
            "head, 32 / (15 pi) = 0.68 (it sets where the stream's centre lands); 1.0 is the "
            "free-surface speed sqrt(2 g h_L) of Kennedy's orifice model"
        ),
    )
    load_sample_period_s: float = param(
        0.001,
        lo=1e-4,
        hi=0.01,
        unit="s",
        doc="resolution of the receiver load returned within each tick",
        source="the F/T sensor model samples a 1 kHz load",
    )


@dataclass(frozen=True, slots=True)
class ReceiverGeometry:
    """The receiving container as the stream sees it (world frame, z up).

    Build it once and pass the same object every tick (it is cheap to read, not to build).

    Attributes:
        inner_radius_m: inner radius of the receiving cylinder [m].
        center_xy_m: (x, y) of its axis [m].
        bottom_z_m: height of its inner bottom [m].
        inner_height_m: inner depth [m], or None: no rim check and no overflow.
    """

    inner_radius_m: float
    center_xy_m: tuple[float, float]
    bottom_z_m: float
    inner_height_m: float | None = None

    def __post_init__(self) -> None:
        if not self.inner_radius_m > 0.0:
            raise ConfigError(
                f"ReceiverGeometry.inner_radius_m must be > 0 m, got {self.inner_radius_m}"
            )
        if len(self.center_xy_m) != 2:
            raise ConfigError(
                f"ReceiverGeometry.center_xy_m must be (x, y), got {self.center_xy_m!r}"
            )
        if self.inner_height_m is not None and not self.inner_height_m > 0.0:
            raise ConfigError(
                f"ReceiverGeometry.inner_height_m must be > 0 m or None, got {self.inner_height_m}"
            )

    @property
    def area_m2(self) -> float:
        """Inner cross-section [m^2]."""
        return math.pi * self.inner_radius_m**2


@dataclass(frozen=True)
class SloshMode:
    """First slosh mode of a liquid body as an equivalent pendulum (upright: Abramson/Dodge model).

    Attributes:
        omega_rad_s: natural angular frequency [rad/s].
        frequency_hz: natural frequency [Hz].
        participating_mass_fraction: sloshing (pendulum) mass / liquid mass,
            m1/m = 2 tanh(xi h/R) / ((xi^2 - 1) xi h / R).
        pendulum_length_m: l = g / w^2 = R / (xi tanh(xi h / R)) [m].
        com_excursion_m_per_rad: liquid COM displacement per radian of surface tilt,
            (m1/m) l = 2 R^2 / (xi^2 (xi^2 - 1) h) [m/rad] (a flat tilted surface gives R^2/4h:
            the first mode carries 98.8 % of it).
        bob_height_m: height of the pendulum mass above the inner bottom when upright [m]
            (where the mode's lateral force acts, bottom pressure included:
            h - (cosh(xi h/R) - 2) / (k sinh(xi h/R)), k = xi/R).
        hinge_height_m: pendulum hinge, ``bob_height_m + pendulum_length_m`` [m].
        radius_m: equivalent radius R [m]; depth_m: equivalent depth h [m].
    """

    omega_rad_s: float
    frequency_hz: float
    participating_mass_fraction: float
    pendulum_length_m: float
    com_excursion_m_per_rad: float
    bob_height_m: float
    hinge_height_m: float
    radius_m: float
    depth_m: float


def _mode(radius: float, depth: float) -> tuple[float, float, float, float]:
    """(w [rad/s], m1/m, l [m], bob height above the bottom [m]) of the cylinder's first mode."""
    k = XI_1 / radius
    x = min(k * max(depth, 1e-6), 40.0)
    th = math.tanh(x)
    w2 = _G * k * th
    frac = 2.0 * th / ((XI_1 * XI_1 - 1.0) * x)
    length = 1.0 / (k * th)
    # (cosh x - 2) / sinh x, written to stay finite for large x
    ratio = 1.0 / th - 2.0 / math.sinh(x) if x < 40.0 else 1.0
    bob = depth - ratio / k
    return math.sqrt(w2), frac, length, bob


def slosh_mode(container: Container, volume: float, theta: float = 0.0) -> SloshMode:
    """First slosh mode of ``volume`` [m^3] in ``container`` with its surface tilted by ``theta``.

    Upright (``theta = 0``) this is the textbook cylinder mode for the cup's radius at the
    surface and the fill depth. Tilted, the same formula on the equivalent cylinder (radius =
    half the free surface's length along the tilt plane, depth = volume / surface area).
    """
    if not 0.0 < volume <= container.total_volume * (1 + 1e-12):
        raise ConfigError(
            f"volume {volume} m^3 must be in (0, {container.total_volume}] m^3 for a slosh mode"
        )
    _, area, _, _ = container.lookup(volume, abs(theta))
    if theta == 0.0:
        radius = float(container.radius_at(container.upright_fill_height(volume)))
    else:
        radius = 0.5 * container.surface_extent_fast(volume, abs(theta))
    depth = volume / area
    w, frac, length, bob = _mode(radius, depth)
    return SloshMode(
        omega_rad_s=w,
        frequency_hz=w / (2.0 * math.pi),
        participating_mass_fraction=frac,
        pendulum_length_m=length,
        com_excursion_m_per_rad=frac * length,
        bob_height_m=bob,
        hinge_height_m=bob + length,
        radius_m=radius,
        depth_m=depth,
    )


@dataclass(slots=True)
class LiquidStep:
    """What one :meth:`Liquid.step` did and where things stand at the end of the tick.

    Attributes:
        t_s: time at the end of the tick [s].
        outflow_m3: volume that left over the lip during the tick [m^3].
        outflow_rate_m3s: its mean rate [m^3/s].
        head_m: head of the surface above the lip at the end of the tick [m] (negative: below).
        exit_speed_m_s: horizontal exit speed of the stream,
            ``exit_speed_factor * sqrt(2 g (h_L - h_w))`` [m/s].
        surface_tilt_rad: free-surface tilt theta_s in the container frame, end of tick [rad].
        source_volume_m3: liquid left in the source [m^3]; source_mass_kg: its mass [kg].
        source_com_c: its centre of mass in the container frame, shape (3,) [m].
        source_force_c: force on the container not carried by a rigid liquid body at
            ``source_com_c`` (slosh-mass reaction and the jet's reaction), container frame,
            shape (3,) [N].
        receiver_load_n: vertical load on the receiver, mean over each load sample period of
            the tick (weight of the received water + stream impact), shape (n,) [N].
        impact_force_n: the impact part of it, shape (n,) [N] (acts at ``landing_xy_w``; the
            weight acts at the receiver's axis).
        load_dt_s: duration of each load sample [s] (n * load_dt_s = dt).
        landing_xy_w: where the stream last landed during the tick (received or spilled),
            shape (2,) [m]; NaN when nothing landed.
        received_m3: volume that landed in the receiver during the tick [m^3].
        spilled_m3: volume that missed it (or overflowed) during the tick [m^3].
        first_outflow: True on the tick in which water first left the lip.
    """

    t_s: float
    outflow_m3: float
    outflow_rate_m3s: float
    head_m: float
    exit_speed_m_s: float
    surface_tilt_rad: float
    source_volume_m3: float
    source_mass_kg: float
    source_com_c: np.ndarray
    source_force_c: np.ndarray
    receiver_load_n: np.ndarray
    impact_force_n: np.ndarray
    load_dt_s: float
    landing_xy_w: np.ndarray
    received_m3: float
    spilled_m3: float
    first_outflow: bool


_NAN2 = (math.nan, math.nan)
_NAN_XY = np.array(_NAN2)
_NAN_XY.flags.writeable = False


_state = functools.partial(kernels.state_property, "_S")
"""A float of the liquid's state vector (what the compiled step reads and writes)."""


def _optional(flag: int, i: int, k: int) -> property:
    """A tuple of ``k`` floats of the state vector, or None while its flag is 0."""

    def get(self: Liquid) -> tuple | None:
        return tuple(self._S[i:i + k].tolist()) if self._S[flag] else None

    def set_(self: Liquid, value: tuple | None) -> None:
        if value is None:
            self._S[flag] = 0.0
        else:
            self._S[flag] = 1.0
            self._S[i:i + k] = value

    return property(get, set_)


def _maybe(i: int, doc: str) -> property:
    """A float of the state vector, None while it is NaN."""

    def get(self: Liquid) -> float | None:
        x = float(self._S[i])
        return None if math.isnan(x) else x

    def set_(self: Liquid, value: float | None) -> None:
        self._S[i] = math.nan if value is None else value

    return property(get, set_, doc=doc)


@functools.lru_cache(maxsize=8)
def _hinge_table(container: Container) -> tuple[float, np.ndarray]:
    """The hinge height of the upright-equivalent pendulum vs volume on a uniform grid of 201
    volumes: ``(volume step [m^3], heights [m])``, a property of the container alone (computed
    once per container; the liquids share the array and only read it)."""
    n = 201
    dv = container.total_volume / (n - 1)
    H = container.height
    zh = []
    for j in range(n):
        vol = max(j * dv, 1e-3 * container.total_volume)
        depth = container.upright_fill_height(vol)
        _, _, length, bob = _mode(float(container.radius_at(depth)), depth)
        zh.append(min(max(bob + length, 0.0), 3.0 * H))
    return dv, np.array(zh)


class Liquid:
    """The water of one pour: source container, stream, receiver, spill.

    Args:
        container: the source container's geometry.
        params: liquid physics (defaults if None).
        initial_volume: water in the source at the start [m^3], 0 .. ``container.total_volume``.
        theta0: tilt of the container at the start [rad] (the surface starts level and still).
        t0: clock at the start [s].
    """

    # the state lives in one float64 vector (kernels.L_*) that the compiled step advances
    _t = _state(kernels.L_T, "clock [s]")
    _theta = _state(kernels.L_THETA, "container tilt [rad]")
    _v = _state(kernels.L_V, "source volume [m^3]")
    _beta = _state(kernels.L_BETA, "slosh angle [rad]")
    _dbeta = _state(kernels.L_DBETA, "its rate [rad/s]")
    _beta_y = _state(kernels.L_BETAY, "cross slosh angle [rad]")
    _dbeta_y = _state(kernels.L_DBETAY, "its rate [rad/s]")
    _theta_s = _state(kernels.L_THETAS, "surface tilt [rad]")
    _head = _state(kernels.L_HEAD, "head above the lip [m]")
    _area = _state(kernels.L_AREA, "surface area [m^2]")
    _v_par = _state(kernels.L_VPAR, "hinge speed along the pour direction [m/s]")
    _v_perp = _state(kernels.L_VPERP, "and across it [m/s]")
    _received = _state(kernels.L_RECEIVED, "received volume [m^3]")
    _spilled = _state(kernels.L_SPILLED, "spilled volume [m^3]")
    _last_land = _state(kernels.L_LASTLAND, "landing start of the latest parcel [s]")
    _prev_pose = _optional(kernels.L_HASPOSE, kernels.L_POSE, 6)
    _prev_lip = _optional(kernels.L_HASLIP, kernels.L_LIP, 3)
    first_outflow_time = _maybe(kernels.L_FIRST_T, "Time [s] at the start of the tick in which water first left the "
                                "lip (None before).")
    onset_tilt = _maybe(kernels.L_ONSET, "Container tilt [rad] (mid-tick) when water first left the lip (None before).")

    @property
    def _com(self) -> tuple[float, float, float]:
        S = self._S
        return (float(S[kernels.L_COMX]), float(S[kernels.L_COMY]), float(S[kernels.L_COMZ]))

    @_com.setter
    def _com(self, value: tuple[float, float, float]) -> None:
        self._S[kernels.L_COMX:kernels.L_COMZ + 1] = value

    def __init__(
        self,
        container: Container,
        params: LiquidParams | None = None,
        initial_volume: float = 350e-6,
        theta0: float = 0.0,
        t0: float = 0.0,
    ) -> None:
        self._S = np.zeros(kernels.L_STATE)
        self._S[kernels.L_FIRST_T] = self._S[kernels.L_ONSET] = math.nan
        self.container = container
        self.params = params if params is not None else LiquidParams()
        if not 0.0 <= initial_volume <= container.total_volume * (1 + 1e-12):
            raise ConfigError(
                f"initial_volume = {initial_volume} m^3 is out of range; valid range is "
                f"[0, {container.total_volume:.6g}] m^3 (empty .. brim-full)"
            )
        if not 0.0 <= theta0 <= math.pi:
            raise ConfigError(f"theta0 = {theta0} rad is out of range; valid range is [0, pi]")
        p = self.params
        self._c = p.discharge_coefficient
        self._zeta = p.slosh_damping_ratio
        self._hw = p.wetting_head_m
        self._period = p.load_sample_period_s
        self._exit = p.exit_speed_factor
        self._R = container.rim_radius
        self._H = container.height

        self.initial_volume = float(initial_volume)
        self._v = float(initial_volume)
        self._received = 0.0
        self._spilled = 0.0
        # the stream: rows [land_start, land_end, remaining, total, v_impact, x, y, inside],
        # ordered by landing start; the first _S[L_NPARCELS] rows are in flight
        self._P = np.zeros((64, 8))
        self._last_land = -math.inf
        self._t = float(t0)
        self._theta = float(theta0)
        self._beta = 0.0
        self._dbeta = 0.0
        self._beta_y = 0.0
        self._dbeta_y = 0.0
        self._theta_s = float(theta0)
        self._prev_pose: tuple[float, float, float, float, float, float] | None = None
        self._prev_lip: tuple[float, float, float] | None = None
        self._v_par = 0.0
        self._v_perp = 0.0
        self._head, self._area, cx, cz = container.lookup(self._v, self._theta_s)
        self._com = (cx, 0.0, cz)
        # hinge height of the upright-equivalent pendulum vs volume (uniform volume grid)
        self._zh_dv, self._zh = _hinge_table(container)
        self._damped = math.sqrt(1.0 - self._zeta**2)
        self._n_cache, self._dt_cache = 0, -1.0
        self._load_key: tuple[int, float] = (-1, -1.0)
        self._load_arr = np.zeros(0)
        self._zeros = np.zeros(0)
        self._tables = container.kernel_tables()
        self._K = np.zeros(kernels.K_SIZE)
        self._K[:8] = (self._c, self._zeta, self._hw, self._exit, self._R, self._H, self._zh_dv, self._damped)
        self._K[kernels.K_RHO:] = (_RHO, _G, XI_1, _EMPTY_M3, _MAX_SPEED2, _MIN_AREA)
        self._K_receiver: ReceiverGeometry | None = None
        self._O = np.zeros(kernels.O_SIZE)
        self._scratch = np.zeros(8)
        self._bufs: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._kernel = kernels.kernel("liquid_step")

    # -- state ---------------------------------------------------------------------------------

    @property
    def time(self) -> float:
        """Clock at the end of the last tick [s]."""
        return self._t

    @property
    def source_volume(self) -> float:
        """Water in the source container [m^3]."""
        return self._v

    @property
    def in_flight_volume(self) -> float:
        """Water in the stream, between the lip and where it lands [m^3]."""
        return math.fsum(self._P[: int(self._S[kernels.L_NPARCELS]), 2].tolist())

    @property
    def received_volume(self) -> float:
        """Water that landed in the receiver [m^3]."""
        return self._received

    @property
    def spilled_volume(self) -> float:
        """Water that missed the receiver or overflowed it [m^3]."""
        return self._spilled

    @property
    def surface_tilt(self) -> float:
        """Free-surface tilt theta_s in the container frame [rad]."""
        return self._theta_s

    @property
    def head(self) -> float:
        """Head of the surface above the lip [m] (negative: below the lip)."""
        return self._head

    def totals(self) -> dict[str, float]:
        """The bookkeeping in millilitres, with the balance error (should be ~1e-12 ml)."""
        inflight = self.in_flight_volume
        err = self._v + inflight + self._received + self._spilled - self.initial_volume
        return {
            "initial_ml": self.initial_volume * 1e6,
            "source_ml": self._v * 1e6,
            "in_flight_ml": inflight * 1e6,
            "received_ml": self._received * 1e6,
            "spilled_ml": self._spilled * 1e6,
            "balance_error_ml": err * 1e6,
        }

    def slosh_mode(self) -> SloshMode | None:
        """First slosh mode of the liquid now in the source (None when empty)."""
        if self._v <= _EMPTY_M3:
            return None
        return slosh_mode(self.container, self._v, self._theta_s)

    def source_inertia_c(self) -> np.ndarray:
        """Rigid-body inertia of the source's liquid about its COM, container frame (3, 3) [kg m^2].

        An upper bound for the wrist (an inviscid liquid barely spins with its cup). Not on the
        per-tick path: ~50 us.
        """
        if self._v <= _EMPTY_M3:
            return np.zeros((3, 3))
        return self.container.surface_geometry(self._v, self._theta_s).inertia_kgm2

    def reset_motion(self) -> None:
        """Forget the previous lip pose: call after the arm jumped kinematically (a teleport
        between calls). The next step then sees no hinge or lip velocity. Jumps faster than
        3 m/s are recognised as such anyway."""
        self._prev_pose = None
        self._prev_lip = None
        self._v_par = self._v_perp = 0.0

    def snapshot(self, dt: float = 0.01) -> LiquidStep:
        """The current state as a :class:`LiquidStep` of zero flow, without advancing time.

        For the world's initial load before anything moves; the load arrays have the sample
        count of a ``dt`` tick.
        """
        n = self._samples(dt)
        mass = _RHO * self._v
        return LiquidStep(
            self._t,
            0.0,
            0.0,
            self._head,
            0.0,
            self._theta_s,
            self._v,
            mass,
            np.array(self._com),
            np.zeros(3),
            np.full(n, _RHO * _G * self._received),
            np.zeros(n),
            dt / n,
            np.array(_NAN2),
            0.0,
            0.0,
            False,
        )

    # -- the tick ------------------------------------------------------------------------------

    def step(
        self,
        dt: float,
        theta: float,
        theta_rate: float,
        lip_pos_w: Sequence[float] | np.ndarray,
        pour_dir_w: Sequence[float] | np.ndarray,
        receiver: ReceiverGeometry,
    ) -> LiquidStep:
        """Advance the water by one tick of ``dt`` seconds.

        Args:
            dt: tick length [s] (> 0); the tilt moves linearly from the previous call's
                ``theta`` to this one over the tick.
            theta: container tilt at the end of the tick [rad] (0 upright, + lip down).
            theta_rate: tilt rate at the end of the tick [rad/s] (drags the surface).
            lip_pos_w: lip point in the world at the end of the tick, shape (3,) [m].
            pour_dir_w: horizontal unit vector the lip points along, shape (3,).
            receiver: the receiving container (reuse one object).

        Returns:
            A :class:`LiquidStep`.
        """
        if not dt > 0.0:
            raise ConfigError(f"Liquid.step dt = {dt} s must be > 0")
        if type(lip_pos_w) is np.ndarray:
            lx, ly, lz = lip_pos_w.tolist()
        else:
            lx, ly, lz = float(lip_pos_w[0]), float(lip_pos_w[1]), float(lip_pos_w[2])
        if type(pour_dir_w) is np.ndarray:
            dx, dy, _ = pour_dir_w.tolist()
        else:
            dx, dy = float(pour_dir_w[0]), float(pour_dir_w[1])
        n, bufs, received0 = self._begin(dt, receiver)
        V, D, ret, weir, ext, CT = self._tables
        load, impact, landed = bufs
        self._kernel(self._S, self._K, self._zh, self._P, V, D, ret, weir, ext, CT, float(dt), float(theta),
                     float(theta_rate), lx, ly, lz, dx, dy, load, impact, landed, self._scratch, self._O)
        return self._finish(dt, n, bufs, received0)

    def _begin(self, dt: float, receiver: ReceiverGeometry) -> tuple[int, tuple, float]:
        """What a step needs before the compiled step runs: the receiver's constants, a free
        parcel row, the load sample count and buffers (``(n, (load, impact, landed), received
        volume before the step)``)."""
        if receiver is not self._K_receiver:
            self._set_receiver(receiver)
        S, P = self._S, self._P
        if S[kernels.L_NPARCELS] >= P.shape[0] - 1:  # keep a free row for this tick's parcel
            self._P = P = np.concatenate([P, np.zeros_like(P)])
        n = self._n_cache if dt == self._dt_cache else self._samples(dt)
        bufs = self._bufs.get(n)
        if bufs is None:
            bufs = self._bufs[n] = (np.zeros(n), np.zeros(n), np.zeros(n))
        return n, bufs, S[kernels.L_RECEIVED]

    def _finish_load(self, dt: float, n: int, bufs: tuple, received0: float) -> tuple[np.ndarray, np.ndarray, float,
                                                                                     bool]:
        """What the world's sensing reads of the compiled step just run: :meth:`_finish`'s
        ``(receiver_load_n, landing_xy_w, load_dt_s, first_outflow)`` (the same arrays), without
        building the whole :class:`LiquidStep`."""
        first, was_landed, land_x, land_y = self._O[kernels.O_FIRST:kernels.O_LANDY + 1].tolist()
        if was_landed:
            return bufs[0].copy(), np.array((land_x, land_y)), dt / n, first != 0.0
        if self._load_key != (n, received0):
            self._nothing_landed(n, received0)
        return self._load_arr, _NAN_XY, dt / n, first != 0.0

    def _nothing_landed(self, n: int, received0: float) -> None:
        """One shared read-only load array per (samples, received volume), for ticks where
        nothing lands."""
        arr = np.full(n, _RHO * _G * received0)
        arr.flags.writeable = False
        self._load_arr, self._load_key = arr, (n, received0)
        zeros = np.zeros(n)
        zeros.flags.writeable = False
        self._zeros = zeros

    def _finish(self, dt: float, n: int, bufs: tuple, received0: float) -> LiquidStep:
        """The :class:`LiquidStep` of the compiled step just run (its outputs in ``self._O``)."""
        S = self._S
        load, impact, _ = bufs
        (dv, v_exit, head, theta_s1, v1, mass, cx, cy, cz, fx, fy, fz, first, was_landed, land_x, land_y, d_rec,
         d_spill) = self._O.tolist()
        if was_landed:
            receiver_load = load.copy()
            impact_arr = impact.copy()
            landing_xy = np.array((land_x, land_y))
        else:
            if self._load_key != (n, received0):
                self._nothing_landed(n, received0)
            receiver_load = self._load_arr
            impact_arr = self._zeros
            landing_xy = _NAN_XY
        return LiquidStep(
            float(S[kernels.L_T]),
            dv,
            dv / dt,
            head,
            v_exit,
            theta_s1,
            v1,
            mass,
            np.array((cx, cy, cz)),
            np.array((fx, fy, fz)),
            receiver_load,
            impact_arr,
            dt / n,
            landing_xy,
            d_rec,
            d_spill,
            first != 0.0,
        )

    def _set_receiver(self, rc: ReceiverGeometry) -> None:
        """The receiver's constants for the compiled step (set when another receiver is passed)."""
        K = self._K
        K[kernels.K_RRAD] = rc.inner_radius_m
        K[kernels.K_RCX], K[kernels.K_RCY] = rc.center_xy_m
        K[kernels.K_RBOT] = rc.bottom_z_m
        K[kernels.K_RTOP] = math.nan if rc.inner_height_m is None else rc.inner_height_m
        K[kernels.K_RCAP] = math.nan if rc.inner_height_m is None else rc.area_m2 * rc.inner_height_m
        K[kernels.K_RPIRR] = math.pi * rc.inner_radius_m * rc.inner_radius_m
        self._K_receiver = rc

    def _samples(self, dt: float) -> int:
        """Load samples per tick for ``dt`` (cached for the usual constant tick)."""
        n = max(1, int(dt / self._period + 0.5))
        self._n_cache, self._dt_cache = n, dt
        return n
