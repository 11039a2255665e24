"""The held source container: an axisymmetric cup, what it retains at a tilt, and the liquid's shape.

Container frame ("c"): origin at the inner bottom centre, ``z`` along the axis (up when upright),
``+x`` toward the pouring lip, ``y = z x x``. A tilt ``theta >= 0`` is a right-handed rotation
of the container about its own ``y`` axis, ``R_wc = R_y(theta)`` when the world ``x`` axis is the
horizontal pour direction: it carries the lip point ``(r_rim, 0, H)`` downward, so the lip is the
lowest point of the rim for every ``theta`` in ``(0, pi)``. In the container frame the world
"up" direction is therefore

    u(theta) = (-sin(theta), 0, cos(theta)),

and the height of a point ``p`` (container frame) above the container origin, along world up, is
``u . p = -x sin(theta) + z cos(theta)``. The lip sits at ``h_lip = H cos(theta) - r_rim sin(theta)``.

A still liquid whose surface is tilted by ``theta`` relative to the container axis fills
``{interior points with u(theta) . p <= h}``. Every geometric quantity below is the exact integral
of that region over the inner profile ``r(z)`` (piecewise linear between knots): each ``z`` slice
is a disk cut by a chord, whose area and moments have closed forms, and the integral over ``z`` is
split at the profile knots and at the heights where the plane enters and leaves the slice, then
done by Gauss-Legendre after a cosine change of variable (which absorbs the square-root endpoint
behaviour, so a few nodes give ~1e-10 relative accuracy). It runs once per distinct
:class:`ContainerParams` (cached) into tables that the per-tick liquid model interpolates.

Closed forms for a cylinder (``reference/liquid-models.md`` section 2.3) are the test oracle.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from pourfeel.config import Params, param
from pourfeel.errors import ConfigError
from pourfeel.units import GRAVITY, WATER_DENSITY

_N_ROWS = 181
"""Tilt rows of the liquid-shape table over [0, pi] (1 deg apart)."""
_N_LEVELS = 201
"""Surface heights per row, uniform between the lowest and the highest interior point."""
_N_RETAINED = 3601
"""Tilts of the retained-volume table over [0, pi] (0.05 deg apart)."""
_N_WEIR = 2001
"""Points of the weir table, uniform in sqrt(head) up to _WEIR_MAX_M."""
_WEIR_MAX_M = 1.0
"""Largest rim-plane head of the weir table [m]; beyond it the flow is extrapolated as sqrt."""
_GAUSS = 8
"""Gauss nodes per sub-interval of the z integral."""
_S_FLOOR = 1e-9
"""Smallest sin(theta) used, so that the upright case is the limit of a tiny tilt."""
_CHUNK = 24
"""Tilt rows integrated per numpy batch (bounds the temporaries to a few MB)."""
_N_EXT_ROWS = 37
"""Tilt rows (5 deg apart) of the surface-extent table (for the slosh mode's length scale)."""
_N_EXT_LEVELS = 51
"""Volumes (total / 50 apart) of the surface-extent table."""

MAX_PROFILE_KNOTS = 100_000
"""Most knots a given profile may have (a measured cup at 1 um steps over 10 cm); more is refused."""
MODEL_KNOTS = 64
"""Most knots the tables are integrated over. Building them costs ~45 ms per knot, so a longer
profile is modelled by at most this many of its own knots (see :meth:`ContainerParams.model_knots`)."""
MODEL_TOLERANCE_M = 1e-6
"""Radial deviation [m] at which the model of a long profile stops adding knots (before MODEL_KNOTS)."""
MODEL_MAX_VOLUME_ERROR = 0.01
"""Largest bound on the model's volume error, as a fraction of the brim-full volume, that is
accepted; a profile too detailed for MODEL_KNOTS knots beyond it is refused."""
MIN_KNOT_SPACING_M = 1e-8
"""Smallest height step between profile knots [m]."""


@dataclass(frozen=True)
class ContainerParams(Params):
    """Inner geometry and mass of the held source container (a cylinder by default).

    A general axisymmetric cup is given by ``profile_z_m`` / ``profile_r_m``: the inner radius at
    knots from the bottom (z = 0) to the rim (z = ``inner_height_m``), linear in between. The
    rim radius (the last knot) must equal ``inner_radius_m``, so that no field is ever ignored.
    """

    inner_radius_m: float = param(
        0.04,
        lo=0.01,
        hi=0.2,
        unit="m",
        doc="inner radius at the rim (the pouring lip); the radius everywhere for a cylinder",
        source="holds 502.7 ml at 10 cm depth: the paper's 350 ml with head room (>= 400 ml)",
    )
    inner_height_m: float = param(
        0.10,
        lo=0.02,
        hi=0.4,
        unit="m",
        doc="inner depth from the inner bottom to the rim",
        source="a 8 cm wide, 10 cm deep cup; the paper does not give its cup's size",
    )
    profile_z_m: tuple[float, ...] = param(
        (),
        lo=0.0,
        hi=0.4,
        unit="m",
        doc="heights of the inner-profile knots, 0 ... inner_height_m, strictly increasing; () = cylinder",
        source="geometry choice",
        max_len=MAX_PROFILE_KNOTS,
    )
    profile_r_m: tuple[float, ...] = param(
        (),
        lo=0.002,
        hi=0.2,
        unit="m",
        doc="inner radius at each profile knot (the last one equals inner_radius_m); () = cylinder",
        source="geometry choice",
        max_len=MAX_PROFILE_KNOTS,
    )
    wall_thickness_m: float = param(
        0.002,
        lo=0.0003,
        hi=0.02,
        unit="m",
        doc="wall and bottom thickness (outer radius = inner + this)",
        source="injection-moulded polypropylene cups and beakers: 1-3 mm walls",
    )
    empty_mass_kg: float = param(
        0.10,
        lo=0.005,
        hi=2.0,
        unit="kg",
        doc="mass of the empty container",
        source="a rigid ~500 ml plastic beaker weighs 60-120 g; the paper does not give its cup's mass",
    )

    def validate(self) -> None:
        zs, rs = self.profile_z_m, self.profile_r_m
        if len(zs) != len(rs):
            raise ConfigError(
                f"ContainerParams.profile_z_m has {len(zs)} knots but profile_r_m has {len(rs)}; "
                "give both with the same length, or both empty for a cylinder"
            )
        if not zs:
            return
        if len(zs) < 2:
            raise ConfigError(
                "ContainerParams.profile_z_m needs at least 2 knots (bottom and rim), or none for a cylinder"
            )
        if abs(zs[0]) > 1e-12:
            raise ConfigError(
                f"ContainerParams.profile_z_m must start at 0 (the bottom), got {zs[0]}"
            )
        z = np.asarray(zs, float)
        dz = np.diff(z)
        if np.any(dz < MIN_KNOT_SPACING_M):
            i = int(np.argmax(dz < MIN_KNOT_SPACING_M))
            raise ConfigError(
                f"ContainerParams.profile_z_m must be strictly increasing (steps >= {MIN_KNOT_SPACING_M:g} m), "
                f"got profile_z_m[{i}] = {zs[i]:g}, profile_z_m[{i + 1}] = {zs[i + 1]:g}"
            )
        if abs(zs[-1] - self.inner_height_m) > 1e-9:
            raise ConfigError(
                f"ContainerParams.profile_z_m must end at inner_height_m = {self.inner_height_m}, "
                f"got {zs[-1]}"
            )
        if abs(rs[-1] - self.inner_radius_m) > 1e-9:
            raise ConfigError(
                f"ContainerParams.profile_r_m must end at the rim radius inner_radius_m = "
                f"{self.inner_radius_m}, got {rs[-1]}"
            )
        if len(zs) > MODEL_KNOTS:
            _, _, dev = _model_profile(zs, rs)
            r = np.asarray(rs, float)
            total = float(np.sum(math.pi / 3.0 * dz * (r[:-1] ** 2 + r[:-1] * r[1:] + r[1:] ** 2)))
            bound = 2.0 * math.pi * float(r.max()) * dev * self.inner_height_m
            if bound > MODEL_MAX_VOLUME_ERROR * total:
                raise ConfigError(
                    f"ContainerParams.profile_r_m: {len(zs)} knots are too detailed to model with "
                    f"{MODEL_KNOTS}: the best {MODEL_KNOTS}-knot model deviates by {dev * 1e3:.3f} mm "
                    f"(volume error up to {bound * 1e6:.1f} ml, limit {MODEL_MAX_VOLUME_ERROR:.0%} of "
                    f"{total * 1e6:.1f} ml); smooth the profile or give at most {MODEL_KNOTS} knots"
                )

    def knots(self) -> tuple[np.ndarray, np.ndarray]:
        """Profile knots as given (z [m], r [m]), shapes (K+1,), cylinder included."""
        if not self.profile_z_m:
            return (
                np.array([0.0, self.inner_height_m]),
                np.array([self.inner_radius_m, self.inner_radius_m]),
            )
        return np.asarray(self.profile_z_m, float), np.asarray(self.profile_r_m, float)

    def model_knots(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Knots the container is modelled with: (z [m], r [m], largest radial deviation [m]).

        A profile of at most :data:`MODEL_KNOTS` knots is used as given (deviation 0). A longer
        one (a measured cup) is modelled by a subset of its own knots, bottom and rim included,
        chosen greedily: each added knot is the given knot farthest from the current piecewise-
        linear model, until the deviation is at most :data:`MODEL_TOLERANCE_M` or there are
        :data:`MODEL_KNOTS`. Since the model and the profile differ by at most ``dev`` in radius
        at every height, any liquid body they hold (every tilt, every volume) differs by at most
        ``2 pi r_max dev H`` [m^3]; validation refuses a profile for which that exceeds
        :data:`MODEL_MAX_VOLUME_ERROR` of its volume.
        """
        if len(self.profile_z_m) <= MODEL_KNOTS:
            z, r = self.knots()
            return z, r, 0.0
        z, r, dev = _model_profile(self.profile_z_m, self.profile_r_m)
        return z.copy(), r.copy(), dev


@lru_cache(maxsize=4)
def _model_profile(zs: tuple[float, ...], rs: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray, float]:
    """Greedy subset of at most MODEL_KNOTS knots of a long profile (see ``model_knots``)."""
    z, r = np.asarray(zs, float), np.asarray(rs, float)
    keep = np.zeros(z.size, bool)
    keep[[0, -1]] = True
    while True:
        idx = np.flatnonzero(keep)
        err = np.abs(r - np.interp(z, z[idx], r[idx]))
        i = int(np.argmax(err))
        dev = float(err[i])
        if dev <= MODEL_TOLERANCE_M or idx.size >= MODEL_KNOTS:
            return z[idx], r[idx], dev
        keep[i] = True


@dataclass(frozen=True)
class SurfaceGeometry:
    """The liquid body for one (volume, surface tilt), all in the container frame.

    Attributes:
        plane_height_m: free-surface height above the container origin along world up [m].
        head_m: that height above the lip, ``plane_height_m - h_lip`` [m]; negative below the lip.
        surface_area_m2: free-surface area inside the container at that height [m^2].
        com_m: centre of mass of the liquid, shape (3,) [m].
        inertia_kgm2: rigid-body inertia of the liquid (water) about its COM, shape (3, 3)
            [kg m^2]. An upper bound on what the wrist feels: an inviscid liquid does not spin up.
    """

    plane_height_m: float
    head_m: float
    surface_area_m2: float
    com_m: np.ndarray
    inertia_kgm2: np.ndarray


def _gauss_cos(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes (fractions of an interval) and weights (times its length) after z = (1 - cos phi)/2."""
    x, w = np.polynomial.legendre.leggauss(n)
    phi = (x + 1.0) * (math.pi / 2.0)
    return (1.0 - np.cos(phi)) / 2.0, w * np.sin(phi) * (math.pi / 4.0)


_FRAC, _WT = _gauss_cos(_GAUSS)


def plane_integrals(
    theta: np.ndarray, h: np.ndarray, zk: np.ndarray, rk: np.ndarray
) -> dict[str, np.ndarray]:
    """Integrals over ``{interior: -x sin(theta) + z cos(theta) <= h}`` for a profile.

    Args:
        theta: surface tilts [rad] in [0, pi], shape (P,).
        h: plane heights along world up [m], shape (P,).
        zk, rk: profile knots [m], shapes (K+1,).

    Returns:
        ``V`` [m^3], first moments ``Mx, Mz`` [m^4], second moments ``Sxx, Syy, Szz, Sxz`` [m^5]
        and the free-surface area ``As`` [m^2], each shape (P,).
    """
    theta = np.asarray(theta, float)
    h = np.asarray(h, float)
    s = np.maximum(np.sin(theta), _S_FLOOR)[:, None, None]
    c = np.cos(theta)[:, None, None]
    hh = h[:, None, None]
    P = theta.shape[0]
    acc = {k: np.zeros(P) for k in ("V", "Mx", "Mz", "Sxx", "Syy", "Szz", "Sxz", "C")}
    for k in range(len(zk) - 1):
        za, zb, ra, rb = float(zk[k]), float(zk[k + 1]), float(rk[k]), float(rk[k + 1])
        m = (rb - ra) / (zb - za)
        b0 = ra - m * za
        cuts = []
        for sg in (1.0, -1.0):
            # where the plane meets the wall line x = sg * r(z) inside this segment
            den = c[:, 0, 0] - sg * s[:, 0, 0] * m
            num = h + sg * s[:, 0, 0] * b0
            safe = np.abs(den) > 1e-14
            zc = np.where(safe, num / np.where(safe, den, 1.0), za)
            cuts.append(np.clip(zc, za, zb))
        lo, hi = np.minimum(cuts[0], cuts[1]), np.maximum(cuts[0], cuts[1])
        start = np.stack([np.full(P, za), lo, hi], axis=1)[:, :, None]
        length = np.stack([lo - za, hi - lo, zb - hi], axis=1)[:, :, None]
        z = start + length * _FRAC
        w = length * _WT
        r = ra + m * (z - za)
        r2 = r * r
        x0 = np.clip((z * c - hh) / s, -r, r)
        a = np.sqrt(np.maximum(r2 - x0 * x0, 0.0))
        alpha = np.arccos(np.clip(x0 / r, -1.0, 1.0))
        area = r2 * alpha - x0 * a
        mx = (2.0 / 3.0) * a * a * a
        acc["V"] += (w * area).sum(axis=(1, 2))
        acc["Mx"] += (w * mx).sum(axis=(1, 2))
        acc["Mz"] += (w * z * area).sum(axis=(1, 2))
        acc["Szz"] += (w * z * z * area).sum(axis=(1, 2))
        acc["Sxz"] += (w * z * mx).sum(axis=(1, 2))
        acc["Sxx"] += (w * (r2 * r2 * alpha - x0 * (2.0 * x0 * x0 - r2) * a) / 4.0).sum(axis=(1, 2))
        acc["Syy"] += (
            w * (r2 * r2 * alpha / 4.0 - x0 * (5.0 * r2 - 2.0 * x0 * x0) * a / 12.0)
        ).sum(axis=(1, 2))
        acc["C"] += (w * 2.0 * a).sum(axis=(1, 2))
    acc["As"] = acc.pop("C") / s[:, 0, 0]
    return acc


def _height_range(
    theta: np.ndarray, zk: np.ndarray, rk: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Lowest and highest interior heights along world up [m] at each tilt (attained at knots)."""
    s, c = np.sin(theta)[:, None], np.cos(theta)[:, None]
    lo = (zk[None, :] * c - rk[None, :] * s).min(axis=1)
    hi = (zk[None, :] * c + rk[None, :] * s).max(axis=1)
    return lo, hi


def _weir_q90(hp: np.ndarray, rim_r: float) -> np.ndarray:
    """Ideal flow (c = 1) over a circular rim in a vertical plane, head ``hp`` [m] -> [m^3/s].

    q = int_0^min(hp, 2R) W(d) sqrt(2 g (hp - d)) dd with the chord W(d) = 2 sqrt(d (2R - d)).
    """
    frac, wt = _gauss_cos(48)
    top = np.minimum(hp, 2.0 * rim_r)[:, None]
    d = top * frac
    width = 2.0 * np.sqrt(np.maximum(d * (2.0 * rim_r - d), 0.0))
    return (top * wt * width * np.sqrt(2.0 * GRAVITY * np.maximum(hp[:, None] - d, 0.0))).sum(
        axis=1
    )


@dataclass(frozen=True)
class _Tables:
    total_volume: float
    ret_theta: np.ndarray
    ret_volume: np.ndarray
    row_theta: np.ndarray
    grid: dict[str, np.ndarray]  # each (rows, levels): V, h, eta, As, cx, cz, ixx, iyy, izz, ixz
    weir_g: np.ndarray
    upright_volume: np.ndarray  # (levels,) volume at theta = 0 for each fill height
    upright_height: np.ndarray
    extent: np.ndarray  # (_N_EXT_ROWS, _N_EXT_LEVELS) free-surface length along the tilt plane


@lru_cache(maxsize=16)
def _build_tables(p: ContainerParams) -> _Tables:
    zk, rk, _ = p.model_knots()
    H, R = float(zk[-1]), float(rk[-1])

    # retained volume: the plane through the lip, fine in theta
    th = np.linspace(0.0, math.pi, _N_RETAINED)
    h_lip = H * np.cos(th) - R * np.sin(th)
    lo, _ = _height_range(th, zk, rk)
    ret = plane_integrals(th, np.maximum(h_lip, lo), zk, rk)["V"]
    ret = np.minimum.accumulate(np.maximum(ret, 0.0))  # monotone for the inverse (onset angle)
    total = float(plane_integrals(np.zeros(1), np.array([H]), zk, rk)["V"][0])
    ret[0] = total

    # liquid-shape table: rows of tilt, each with uniform plane heights lowest..highest point
    rows = np.linspace(0.0, math.pi, _N_ROWS)
    lo, hi = _height_range(rows, zk, rk)
    frac = np.linspace(0.0, 1.0, _N_LEVELS)
    names = ("V", "h", "eta", "As", "cx", "cz", "ixx", "iyy", "izz", "ixz")
    grid = {k: np.zeros((_N_ROWS, _N_LEVELS)) for k in names}
    for i0 in range(0, _N_ROWS, _CHUNK):
        sl = slice(i0, min(i0 + _CHUNK, _N_ROWS))
        t2 = np.repeat(rows[sl], _N_LEVELS)
        h2 = (lo[sl, None] + (hi[sl] - lo[sl])[:, None] * frac[None, :]).ravel()
        out = plane_integrals(t2, h2, zk, rk)
        shape = (sl.stop - sl.start, _N_LEVELS)
        V = out["V"].reshape(shape)
        V[:, 0] = 0.0
        V[:, -1] = total
        V = np.maximum.accumulate(V, axis=1)
        Vs = np.where(V > 0.0, V, np.inf)
        cx, cz = out["Mx"].reshape(shape) / Vs, out["Mz"].reshape(shape) / Vs
        sxx, syy = out["Sxx"].reshape(shape) / Vs, out["Syy"].reshape(shape) / Vs
        szz, sxz = out["Szz"].reshape(shape) / Vs, out["Sxz"].reshape(shape) / Vs
        # empty limit: the lowest point (take the next level's values)
        for arr in (cx, cz, sxx, syy, szz, sxz):
            arr[:, 0] = arr[:, 1]
        grid["V"][sl] = V
        grid["h"][sl] = h2.reshape(shape)
        grid["eta"][sl] = h2.reshape(shape) - (H * np.cos(rows[sl]) - R * np.sin(rows[sl]))[:, None]
        grid["As"][sl] = out["As"].reshape(shape)
        grid["cx"][sl], grid["cz"][sl] = cx, cz
        # central second moments per unit volume -> inertia per unit mass after * rho * V
        grid["ixx"][sl] = syy + szz - cz * cz
        grid["iyy"][sl] = sxx + szz - cx * cx - cz * cz
        grid["izz"][sl] = sxx + syy - cx * cx
        grid["ixz"][sl] = -(sxz - cx * cz)

    u = np.linspace(0.0, 1.0, _N_WEIR)
    hp = _WEIR_MAX_M * u * u
    q = _weir_q90(hp, R)
    g = np.empty_like(q)
    g[1:] = q[1:] / (hp[1:] ** 2)
    # small-head limit: W ~ 2 sqrt(2 R d) -> q = 2 sqrt(2R) sqrt(2g) (pi/8) hp^2
    g[0] = 2.0 * math.sqrt(2.0 * R) * math.sqrt(2.0 * GRAVITY) * math.pi / 8.0

    # surface extent along the tilt plane on a coarse (tilt, volume) grid: 5 deg rows are rows
    # of the 1 deg table, so the plane heights come from inverting those rows exactly
    ext = np.zeros((_N_EXT_ROWS, _N_EXT_LEVELS))
    vols = np.linspace(0.0, total, _N_EXT_LEVELS)
    step = (_N_ROWS - 1) // (_N_EXT_ROWS - 1)
    for i in range(_N_EXT_ROWS):
        row = i * step
        hs = np.interp(vols, grid["V"][row], grid["h"][row])
        for j in range(_N_EXT_LEVELS):
            ext[i, j] = _surface_extent(float(hs[j]), float(rows[row]), zk, rk)
    ext[:, 0] = ext[:, 1]

    return _Tables(
        total_volume=total,
        ret_theta=th,
        ret_volume=ret,
        row_theta=rows,
        grid=grid,
        weir_g=g,
        upright_volume=grid["V"][0].copy(),
        upright_height=grid["h"][0].copy(),
        extent=ext,
    )


class Container:
    """Geometry of the source container and of the liquid it holds, from :class:`ContainerParams`.

    Construction integrates the profile once (cached per parameter set, ~0.1 s for a cylinder,
    ~45 ms more per knot of :meth:`ContainerParams.model_knots`, which are at most 64);
    every query after that interpolates tables. Angles [rad], lengths [m], volumes [m^3].
    """

    def __init__(self, params: ContainerParams | None = None) -> None:
        self.params = params if params is not None else ContainerParams()
        zk, rk, dev = self.params.model_knots()
        self._zk, self._rk = zk, rk
        self.profile_deviation_m: float = dev
        """Largest radial deviation of the modelled profile from the given one [m] (0 unless the
        profile has more than :data:`MODEL_KNOTS` knots)."""
        self.height: float = float(zk[-1])
        """Inner height H [m] (rim above the inner bottom)."""
        self.rim_radius: float = float(rk[-1])
        """Inner radius at the rim, the lip's radius R [m]."""
        t = _build_tables(self.params)
        self._t = t
        self.total_volume: float = t.total_volume
        """Brim-full volume [m^3]."""
        self._ret_step = math.pi / (_N_RETAINED - 1)
        self._ret_list = t.ret_volume.tolist()
        self._row_step = math.pi / (_N_ROWS - 1)
        g = t.grid
        # Python lists: per-tick lookups index floats much faster than numpy scalars
        self._V = g["V"].tolist()
        # per row, per level: (head, surface area, com x, com z)
        self._D = [
            list(zip(e, a, x, z, strict=True))
            for e, a, x, z in zip(
                g["eta"].tolist(), g["As"].tolist(), g["cx"].tolist(), g["cz"].tolist(), strict=True
            )
        ]
        self._weir = t.weir_g.tolist()
        self._weir_n = _N_WEIR - 1
        self._up_V = t.upright_volume
        self._up_h = t.upright_height
        self._ext = t.extent.tolist()
        self._ext_dt = math.pi / (_N_EXT_ROWS - 1)
        self._ext_dv = t.total_volume / (_N_EXT_LEVELS - 1)

    def kernel_tables(self) -> tuple[np.ndarray, ...]:
        """The per-tick tables as the liquid's compiled step takes them (built once, cached):
        ``(V (rows, levels), D (rows, levels, 4): head, area, com x, com z, retained volume,
        weir table, surface extent, constants: total volume, retained step, row step, extent
        tilt step, extent volume step, rim radius, weir table top)``; do not write into them."""
        tabs = getattr(self, "_kernel_tables", None)
        if tabs is None:
            g = self._t.grid
            tabs = (np.ascontiguousarray(g["V"], dtype=float),
                    np.ascontiguousarray(np.stack([g["eta"], g["As"], g["cx"], g["cz"]], axis=-1), dtype=float),
                    np.ascontiguousarray(self._t.ret_volume, dtype=float), np.array(self._weir),
                    np.array(self._ext),
                    np.array([self.total_volume, self._ret_step, self._row_step, self._ext_dt, self._ext_dv,
                              self.rim_radius, _WEIR_MAX_M]))
            self._kernel_tables = tabs
        return tabs

    # -- geometry of the cup -------------------------------------------------------------------

    def radius_at(self, z: float | np.ndarray) -> float | np.ndarray:
        """Inner radius at height ``z`` above the inner bottom [m] (clamped to [0, H])."""
        out = np.interp(z, self._zk, self._rk)
        return float(out) if np.ndim(out) == 0 else out

    def lip_height(self, theta: float) -> float:
        """Height of the lip point above the container origin along world up at tilt ``theta`` [m]."""
        return self.height * math.cos(theta) - self.rim_radius * math.sin(theta)

    @staticmethod
    def up_in_container(theta: float) -> np.ndarray:
        """World "up" in the container frame at tilt ``theta``: (-sin theta, 0, cos theta), (3,)."""
        return np.array([-math.sin(theta), 0.0, math.cos(theta)])

    def lip_width(self, z: float, theta: float = math.pi / 2) -> float:
        """Width of the rim opening at height ``z`` [m] above the lip point, at tilt ``theta`` [m].

        The rim is a circle of radius R in a plane tilted by ``theta`` from horizontal; the chord
        at height ``z`` is at distance ``d = z / sin(theta)`` from the lip within that plane, so
        W = 2 sqrt(d (2R - d)) for 0 <= d <= 2R, else 0. At theta = 90 deg this is the usual
        circular-lip law L(h) = 2 sqrt(h (2R - h)); at a depth ``h`` below a surface with head
        ``h_L`` above the lip, use ``z = h_L - h``.
        """
        s = max(math.sin(theta), _S_FLOOR)
        d = z / s
        if d <= 0.0 or d >= 2.0 * self.rim_radius:
            return 0.0
        return 2.0 * math.sqrt(d * (2.0 * self.rim_radius - d))

    def weir_flow(self, head: float, theta: float) -> float:
        """Ideal (c = 1) flow over the lip [m^3/s] for a head ``head`` [m] above it at tilt ``theta``.

        q = int_0^head W(z) sqrt(2 g (head - z)) dz with W from :meth:`lip_width`. Substituting
        z = d sin(theta) gives q = sin(theta)^1.5 q90(head / sin(theta)), so one table of the
        vertical-rim flow q90 serves every tilt; it is stored as q90(hp) / hp^2 (smooth and
        finite at hp = 0) against sqrt(hp). Flow over the far side of the rim (a head above the
        rim's highest point: only a nearly upright, brim-full cup) is not modelled.
        """
        if head <= 0.0:
            return 0.0
        s = math.sin(theta)
        if s < 1e-6:
            s = 1e-6
        hp = head / s
        if hp >= _WEIR_MAX_M:
            g = self._weir[-1] * (_WEIR_MAX_M / hp) ** 1.5
        else:
            x = math.sqrt(hp / _WEIR_MAX_M) * self._weir_n
            i = int(x)
            w = self._weir
            g = w[i] + (x - i) * (w[i + 1] - w[i]) if i < self._weir_n else w[-1]
        return head * head / math.sqrt(s) * g

    # -- retained volume and onset -------------------------------------------------------------

    def retained_volume(self, theta: float | np.ndarray) -> float | np.ndarray:
        """Most liquid the container holds at tilt ``theta`` [rad] (surface through the lip) [m^3]."""
        out = np.interp(np.clip(theta, 0.0, math.pi), self._t.ret_theta, self._t.ret_volume)
        return float(out) if np.ndim(out) == 0 else out

    def retained_volume_fast(self, theta: float) -> float:
        """:meth:`retained_volume` for one float, in pure Python (per-tick use) [m^3]."""
        if theta <= 0.0:
            return self.total_volume
        x = theta / self._ret_step
        i = int(x)
        if i >= _N_RETAINED - 1:
            return self._ret_list[-1]
        f = x - i
        r = self._ret_list
        return r[i] + f * (r[i + 1] - r[i])

    def onset_angle(self, volume: float | np.ndarray) -> float | np.ndarray:
        """Tilt [rad] at which ``volume`` [m^3] reaches the lip (inverse of :meth:`retained_volume`).

        0 for a brim-full container; for an empty one, the tilt at which the retained volume
        first reaches zero (90 deg for a cylinder).
        """
        v, th = self._t.ret_volume[::-1], self._t.ret_theta[::-1]
        # ret_volume is non-increasing; np.interp needs increasing x, and flat zero tails must
        # map to the first zero tilt, so interpolate on the strictly decreasing part only
        nz = int(np.argmax(self._t.ret_volume <= 0.0)) if np.any(self._t.ret_volume <= 0.0) else -1
        if nz > 0:
            v, th = self._t.ret_volume[: nz + 1][::-1], self._t.ret_theta[: nz + 1][::-1]
        out = np.interp(volume, v, th)
        return float(out) if np.ndim(out) == 0 else out

    # -- the liquid body -----------------------------------------------------------------------

    def lookup(self, volume: float, theta: float) -> tuple[float, float, float, float]:
        """Fast per-tick view of the liquid: (head [m], surface area [m^2], com x, com z [m]).

        ``theta`` is the surface tilt in the container frame, clamped to [0, pi]; ``volume``
        [m^3] in [0, total]. Bilinear in (tilt row, volume), the volume located by bisection.
        Pure Python on lists: ~1.5 us.
        """
        if theta <= 0.0:
            theta = 0.0
        elif theta >= math.pi:
            theta = math.pi
        x = theta / self._row_step
        i = int(x)
        if i >= _N_ROWS - 1:
            i = _N_ROWS - 2
        w = x - i
        top = _N_LEVELS - 2
        row = self._V[i]
        j = bisect.bisect_right(row, volume) - 1
        j = 0 if j < 0 else (top if j > top else j)
        v0 = row[j]
        dv = row[j + 1] - v0
        f = (volume - v0) / dv if dv > 0.0 else 0.0
        d = self._D[i]
        e0, a0, x0, z0 = d[j]
        e1, a1, x1, z1 = d[j + 1]
        ea, aa, xa, za = (
            e0 + f * (e1 - e0),
            a0 + f * (a1 - a0),
            x0 + f * (x1 - x0),
            z0 + f * (z1 - z0),
        )
        row = self._V[i + 1]
        j = bisect.bisect_right(row, volume) - 1
        j = 0 if j < 0 else (top if j > top else j)
        v0 = row[j]
        dv = row[j + 1] - v0
        f = (volume - v0) / dv if dv > 0.0 else 0.0
        d = self._D[i + 1]
        e0, a0, x0, z0 = d[j]
        e1, a1, x1, z1 = d[j + 1]
        eb, ab, xb, zb = (
            e0 + f * (e1 - e0),
            a0 + f * (a1 - a0),
            x0 + f * (x1 - x0),
            z0 + f * (z1 - z0),
        )
        return ea + w * (eb - ea), aa + w * (ab - aa), xa + w * (xb - xa), za + w * (zb - za)

    def surface_geometry(self, volume: float, theta: float) -> SurfaceGeometry:
        """The liquid body of ``volume`` [m^3] whose surface is tilted by ``theta`` [rad].

        ``theta < 0`` (a surface sloshed away from the lip while upright) is the mirror image.
        Inertia is that of water (:data:`~pourfeel.units.WATER_DENSITY`).
        """
        if not 0.0 <= volume <= self.total_volume * (1 + 1e-12):
            raise ConfigError(
                f"volume {volume} m^3 is outside [0, {self.total_volume}] m^3 (empty .. brim-full)"
            )
        sign = -1.0 if theta < 0.0 else 1.0
        th = min(abs(theta), math.pi)
        g = self._t.grid
        x = th / self._row_step
        i = min(int(x), _N_ROWS - 2)
        w = x - i
        vals = {}
        for k in ("eta", "As", "cx", "cz", "ixx", "iyy", "izz", "ixz"):
            r0 = np.interp(volume, g["V"][i], g[k][i])
            r1 = np.interp(volume, g["V"][i + 1], g[k][i + 1])
            vals[k] = float((1 - w) * r0 + w * r1)
        # heights are relative to each row's own lip; re-reference the plane to this tilt
        h_plane = vals["eta"] + self.lip_height(th)
        m = WATER_DENSITY * volume
        inertia = m * np.array(
            [
                [vals["ixx"], 0.0, sign * vals["ixz"]],
                [0.0, vals["iyy"], 0.0],
                [sign * vals["ixz"], 0.0, vals["izz"]],
            ]
        )
        return SurfaceGeometry(
            plane_height_m=h_plane,
            head_m=vals["eta"],
            surface_area_m2=vals["As"],
            com_m=np.array([sign * vals["cx"], 0.0, vals["cz"]]),
            inertia_kgm2=inertia,
        )

    def upright_fill_height(self, volume: float) -> float:
        """Depth of ``volume`` [m^3] when upright [m]."""
        return float(np.interp(volume, self._up_V, self._up_h))

    def surface_extent(self, plane_height: float, theta: float) -> float:
        """Length [m] of the free surface along the tilt plane (its chord through the axis, y = 0).

        The surface line ``p(u) = plane_height * up + u * (cos theta, 0, sin theta)`` is clipped
        against the container's axial section ``|x| <= r(z)``, ``0 <= z <= H``.
        """
        return _surface_extent(plane_height, theta, self._zk, self._rk)

    def surface_extent_fast(self, volume: float, theta: float) -> float:
        """:meth:`surface_extent` of the still surface holding ``volume`` [m^3] at tilt ``theta``.

        Bilinear in a coarse (5 deg x total/50) table; pure Python, for per-tick use [m].
        """
        if theta <= 0.0:
            theta = 0.0
        elif theta >= math.pi:
            theta = math.pi
        x = theta / self._ext_dt
        i = int(x)
        if i >= _N_EXT_ROWS - 1:
            i = _N_EXT_ROWS - 2
        w = x - i
        y = volume / self._ext_dv
        if y <= 0.0:
            y = 0.0
        j = int(y)
        if j >= _N_EXT_LEVELS - 1:
            j = _N_EXT_LEVELS - 2
        f = y - j
        r0, r1 = self._ext[i], self._ext[i + 1]
        a = r0[j] + f * (r0[j + 1] - r0[j])
        b = r1[j] + f * (r1[j + 1] - r1[j])
        return a + w * (b - a)

    # -- the empty container's own mass --------------------------------------------------------

    def shell_mass_properties(self) -> tuple[float, np.ndarray, np.ndarray]:
        """Empty container as a thin shell: (mass [kg], COM (3,) [m], inertia about COM (3, 3) [kg m^2]).

        The mass is spread over the side wall (at mid-wall radius) and the bottom disk (at
        mid-thickness below z = 0) in proportion to their areas.
        """
        p = self.params
        t = p.wall_thickness_m
        z = np.linspace(0.0, self.height, 401)
        r = np.asarray(self.radius_at(z)) + 0.5 * t
        zm, rm = 0.5 * (z[1:] + z[:-1]), 0.5 * (r[1:] + r[:-1])
        ds = np.hypot(np.diff(z), np.diff(r))
        a_side = 2.0 * math.pi * rm * ds
        r0 = float(self._rk[0]) + t
        a_bot = math.pi * r0 * r0
        area = a_side.sum() + a_bot
        dm, m_bot = p.empty_mass_kg * a_side / area, p.empty_mass_kg * a_bot / area
        z_bot = -0.5 * t
        zc = float((dm * zm).sum() + m_bot * z_bot) / p.empty_mass_kg
        izz = float((dm * rm * rm).sum() + m_bot * r0 * r0 / 2.0)
        ixx_o = float(
            (dm * (rm * rm / 2.0 + zm * zm)).sum() + m_bot * (r0 * r0 / 4.0 + z_bot * z_bot)
        )
        ixx = ixx_o - p.empty_mass_kg * zc * zc
        return p.empty_mass_kg, np.array([0.0, 0.0, zc]), np.diag([ixx, ixx, izz])


def _surface_extent(plane_height: float, theta: float, zk: np.ndarray, rk: np.ndarray) -> float:
    """Length of the line {u . p = plane_height, y = 0} inside the axial section [m]."""
    s, c = math.sin(theta), math.cos(theta)
    hx, hz = -plane_height * s, plane_height * c
    height = float(zk[-1])
    cuts: list[float] = []
    for k in range(len(zk) - 1):
        za, zb, ra, rb = float(zk[k]), float(zk[k + 1]), float(rk[k]), float(rk[k + 1])
        m = (rb - ra) / (zb - za)
        for sg in (1.0, -1.0):
            # hx + u c = sg (ra + m (hz + u s - za))
            den = c - sg * m * s
            if abs(den) < 1e-14:
                continue
            u = (sg * (ra + m * (hz - za)) - hx) / den
            z = hz + u * s
            if za - 1e-12 <= z <= zb + 1e-12:
                cuts.append(u)
    if abs(s) > 1e-12:
        for zplane, rr in ((0.0, float(rk[0])), (height, float(rk[-1]))):
            u = (zplane - hz) / s
            if abs(hx + u * c) <= rr + 1e-12:
                cuts.append(u)
    if len(cuts) < 2:
        return 0.0
    cuts.sort()
    length = 0.0
    for u0, u1 in zip(cuts, cuts[1:], strict=False):
        um = 0.5 * (u0 + u1)
        x, z = hx + um * c, hz + um * s
        if 0.0 <= z <= height and abs(x) <= float(np.interp(z, zk, rk)) + 1e-12:
            length += u1 - u0
    return length


def cylinder_retained_volume(radius: float, height: float, theta: float) -> float:
    """Closed form of the volume a cylinder retains at tilt ``theta`` (liquid-models.md 2.3) [m^3].

    Regime 1 (base covered, tan(theta) <= H / 2R): pi R^2 (H - R tan(theta)). Regime 2: with
    t = tan(theta), x0 = R - H/t, a = sqrt(R^2 - x0^2):
    t [ (2/3) a^3 - x0 (R^2 (pi/2 - asin(x0/R)) - x0 a) ]. Zero from 90 deg on.
    """
    if theta >= math.pi / 2:
        return 0.0
    t = math.tan(theta)
    if t <= height / (2.0 * radius):
        return math.pi * radius * radius * (height - radius * t)
    x0 = radius - height / t
    a = math.sqrt(max(radius * radius - x0 * x0, 0.0))
    return t * (
        (2.0 / 3.0) * a**3
        - x0 * (radius * radius * (math.pi / 2 - math.asin(x0 / radius)) - x0 * a)
    )
