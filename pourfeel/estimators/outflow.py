"""The estimator's own outflow model: how much liquid a tilted cup can still hold.

This is what the ``hybrid`` estimator knows about the pour besides the joint torques. It is
written from the container's profile as the world config states it (``[source_container]``:
``inner_radius_m``, ``inner_height_m``, ``profile_z_m`` / ``profile_r_m``), the way a user who
knows their cup would; it never reads the simulator's liquid state.

Assumptions (quasi-static geometry, nothing else):

* the cup is axisymmetric, its inner radius linear between the profile knots, and it is held
  upright at the pour pose, so that its tilt from upright is the wrist's rotation since the
  baseline;
* the free surface is a plane through the lowest rim point (the lip) once liquid has started to
  leave: the cup then retains exactly the volume below that plane (``retained_m3``). Liquid above
  the lip (the weir head that drives the flow), the stream, slosh and surface tension are
  ignored: the real cup holds a little more than this while liquid flows, which the learned part
  of the estimator corrects;
* liquid that left does not come back, so what has left is at least ``V0 - retained(max tilt so
  far)`` for a source of ``V0`` (``poured_m3``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from pourfeel.errors import ConfigError

TABLE_POINTS = 721
"""Tilt knots of the retained-volume table over [0, pi/2] (1/8 degree apart)."""
SLICES = 400
"""Horizontal slices of the cup in the volume integral (relative error ~1e-5 for a cylinder)."""


def _segment_area(r: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Area of the part ``x >= a`` of discs of radius ``r`` centred on x = 0 [m^2]."""
    c = np.clip(a / r, -1.0, 1.0)
    return r * r * (np.arccos(c) - c * np.sqrt(1.0 - c * c))


class RetentionModel:
    """Volume an axisymmetric cup retains when tilted, from its inner profile.

    Args:
        z_knots: heights of the profile knots from the inner bottom to the rim [m], increasing.
        r_knots: inner radius at each knot [m] (the last one is the rim, the lip's radius).

    Raises:
        ConfigError: knots that do not describe a cup (fewer than two, not increasing, not
            starting at 0, a radius that is not positive).
    """

    def __init__(self, z_knots: Sequence[float], r_knots: Sequence[float]):
        z = np.asarray(z_knots, dtype=np.float64)
        r = np.asarray(r_knots, dtype=np.float64)
        if z.ndim != 1 or z.shape != r.shape or z.shape[0] < 2:
            raise ConfigError(f"a cup profile needs at least two (z, r) knots of equal count, got {z.shape} and {r.shape}")
        if abs(z[0]) > 1e-12 or not np.all(np.diff(z) > 0):
            raise ConfigError("a cup profile's heights must start at 0 (the bottom) and increase")
        if not np.all(np.isfinite(r)) or np.any(r <= 0):
            raise ConfigError("a cup profile's radii must be finite and > 0")
        self.z_knots = z.copy()
        self.r_knots = r.copy()
        self.height_m = float(z[-1])
        self.lip_radius_m = float(r[-1])
        dz = self.height_m / SLICES
        zs = (np.arange(SLICES) + 0.5) * dz
        rs = np.interp(zs, z, r)
        self.full_m3 = float(np.sum(math.pi * rs * rs) * dz)
        tilts = np.linspace(0.0, math.pi / 2, TABLE_POINTS)
        vol = np.empty(TABLE_POINTS)
        vol[0] = self.full_m3
        vol[-1] = 0.0
        for i in range(1, TABLE_POINTS - 1):
            # liquid below the plane through the lip (x = R, z = H): x >= R - (H - z) / tan(tilt)
            a = self.lip_radius_m - (self.height_m - zs) / math.tan(tilts[i])
            vol[i] = float(np.sum(_segment_area(rs, a)) * dz)
        self._tilts = tilts
        self._vol = np.minimum.accumulate(vol)  # non-increasing in tilt (it is, up to round-off)

    @classmethod
    def from_container(cls, params: object) -> RetentionModel:
        """From a :class:`pourfeel.sim.container.ContainerParams` (the world config's cup)."""
        z, r = params.knots()  # type: ignore[attr-defined]
        return cls(z, r)

    def retained_m3(self, tilt_rad: float | np.ndarray) -> np.ndarray | float:
        """Volume the cup holds with the surface through the lip at ``tilt_rad`` from upright [m^3].

        The full volume at 0 and below, none from pi/2 on.
        """
        t = np.clip(np.asarray(tilt_rad, dtype=np.float64), 0.0, math.pi / 2)
        v = np.interp(t, self._tilts, self._vol)
        return float(v) if v.ndim == 0 else v

    def poured_m3(self, source_m3: float, max_tilt_rad: float | np.ndarray) -> np.ndarray | float:
        """What must have left a cup that held ``source_m3`` once tilted to ``max_tilt_rad`` [m^3]."""
        v = np.maximum(0.0, source_m3 - np.asarray(self.retained_m3(max_tilt_rad)))
        return float(v) if np.ndim(v) == 0 else v
