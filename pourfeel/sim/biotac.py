"""Two BioTac fingertips: the contact mechanics of the grasp and the 19 impedance electrodes.

Two steps, kept apart so each can be checked on its own:

1. :class:`FingertipGrasp` (built once per grasp; :func:`grasp_contact_loads` is the one-shot
   form) says where on each fingertip's skin the contact sits, and its ``loads`` splits the
   wrench the gripper applies to the held object over the two contacts (normal squeeze,
   tangential shear, torsion, friction use).
2. :class:`BioTacPair` turns those loads into 12-bit electrode counts at 100 Hz.

Frames
------
Grasp frame: origin midway between the two contact points; x from finger 1 to finger 2 (the
closing axis); z the approach direction (from the palm toward the fingertips); y = z x x.

BioTac core frame (per finger, hardware-facts.md §5) [mm]: x along the finger, +x toward the
tip; the skin is a sphere (centre at the origin) for x > 0 and a cylinder about the x axis
for x < 0; the electrodes sit on the -z half, which faces the object. Finger 1 sits at
-x_grasp and its -z faces +x_grasp; finger 2 is finger 1 turned by pi about z_grasp::

    finger 1:  x_bt = +z_g,  y_bt = +y_g,  z_bt = -x_g
    finger 2:  x_bt = +z_g,  y_bt = -y_g,  z_bt = +x_g

Loads are those the *object applies to the skin*, in each BioTac frame: the normal force
presses along +z_bt and is reported as a positive number. A grasp offset (the object shifted
from the nominal grasp along z_g / y_g) moves the contact over the skin by the same amount:
+x_bt on both fingers for z_g, +y_bt on finger 1 and -y_bt on finger 2 for y_g.

Electrode response
------------------
The normal force presses a Hertz-like patch of radius a = (3 N R / 4 E*)^(1/3) (a few mm) at
the contact point. The skin compression an electrode sees falls off with its distance d from
the patch centre as a Gaussian whose variance is the electrode's own reach through the fluid
layer (``kernel_mm``^2) plus the patch's (a^2 / 5); the peak scales so that the compressed
volume grows with N. The tangential load drags the skin (the patch centre moves by
shear / shear_stiffness, saturating at max_skin_shift_mm, over the fixed electrodes) and
pushes the fluid toward the side the shear points to: electrodes whose normals face the shear
see more compression, the others less. The sum saturates (the skin bottoms out on the core) and scales by a per-electrode gain;
the reading *falls* with compression:

    counts = baseline - gain_e * counts_per_mm * sat * tanh(compression / sat) + drift + noise

(rising impedance lowers the reported value in this model; the sign is not verified in the
sources, and every estimator subtracts a baseline and learns its own weights). Electrodes are
discrete and a few mm apart while the compression falls off over ~3 mm, so a 1-2 mm shift of
the contact changes the pattern strongly, from the geometry alone.

Contact-geometry terms (on in the calibrated default world; 0 switches each off)
--------------------------------------------------------------------------------
With the tanh alone a 1-2 mm shift mostly changes the *resting* levels: the pour's response
(the held weight's shear dragging the patch across the finger) keeps its pattern, and every
estimator removes a 1 s baseline. Two terms make the response itself depend on where the
contact sits:

* ``film_law_share``: the electrode reads the impedance of the fluid film left between it and
  the skin, ~ 1 / film thickness (5-1000 kOhm over 0.1-30 N, hardware-facts §5), through a
  divider; with the film's fraction ``f = 1 - compression / film_closure_mm`` (floored smoothly
  at 1 / impedance_range) the drop is ``(V(f) - V(1)) / (1 - V(1))`` with
  ``V(f) = 1 / (1 + divider_ratio f)``, mixed with the tanh in the ratio ``film_law_share``. The
  small-signal gain of an electrode is then set by its resting compression: near zero far from
  the patch, steep just before the film closes, small again once the skin rests on it. Which
  electrodes sit in the steep band depends on the contact's place to a millimetre.
* ``shear_lever_mm``: the shear acts on the skin's surface, ``shear_lever_mm`` above the core
  the pressure is read on; its moment shear * lever moves the pressure centre by moment / N
  along the shear, on top of the skin's drag.

The grasp moments themselves are carried almost entirely by the two contacts' differential
shear (lever 2h ~ 84 mm), not by the patches' rolling: a patch's rolling stiffness (~k_n a^2 / 4,
~0.08 N m/rad) is ~2 % of the shear pair's (k_t h^2, ~3.5 N m/rad), so the pressure centre moves
< 0.1 mm that way and is not modelled; torsion about the patch normal turns a round pattern about
its own centre and changes nothing either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from pourfeel.config import Params, param
from pourfeel.errors import ConfigError, PourfeelError
from pourfeel.robot.base import N_ELECTRODES, N_FINGERS
from pourfeel.sim import kernels
from pourfeel.sim.sensors import RowStream, SensorInputError

# --------------------------------------------------------------------------------------------
# Geometry (hardware-facts.md §5)
# --------------------------------------------------------------------------------------------

ELECTRODE_POS_MM = np.array([
    [0.993, -4.855, -1.116], [-2.700, -3.513, -3.670], [-6.200, -3.513, -3.670],
    [-8.000, -4.956, -1.116], [-10.500, -3.513, -3.670], [-13.400, -4.956, -1.116],
    [4.763, 0.000, -2.330], [3.031, -1.950, -3.330], [3.031, 1.950, -3.330],
    [1.299, 0.000, -4.330], [0.993, 4.855, -1.116], [-2.700, 3.513, -3.670],
    [-6.200, 3.513, -3.670], [-8.000, 4.956, -1.116], [-10.500, 3.513, -3.670],
    [-13.400, 4.956, -1.116], [-2.800, 0.000, -5.080], [-9.800, 0.000, -5.080],
    [-13.600, 0.000, -5.080],
])
"""Electrode positions E1..E19 on the BioTac core [mm], shape (19, 3) (core frame)."""

_NORMALS = np.array([
    [0.196, -0.956, -0.220], [0.0, -0.692, -0.722], [0.0, -0.692, -0.722],
    [0.0, -0.976, -0.220], [0.0, -0.692, -0.722], [0.0, -0.976, -0.220],
    [0.5, 0.0, -0.866], [0.5, 0.0, -0.866], [0.5, 0.0, -0.866],
    [0.5, 0.0, -0.866], [0.196, 0.956, -0.220], [0.0, 0.692, -0.722],
    [0.0, 0.692, -0.722], [0.0, 0.976, -0.220], [0.0, 0.692, -0.722],
    [0.0, 0.976, -0.220], [0.0, 0.0, -1.0], [0.0, 0.0, -1.0], [0.0, 0.0, -1.0],
])
ELECTRODE_NORMALS = _NORMALS / np.linalg.norm(_NORMALS, axis=1, keepdims=True)
"""Outward unit normals of the electrodes, shape (19, 3) (published values, renormalised)."""

SKIN_RADIUS_MM = 7.0
"""Outer skin radius [mm]: the surface projections of the electrodes lie ~1.9 mm outside the
5.08 mm electrode radius (TAMS ``force.h``, e.g. E1 at y = -6.69 mm; hardware-facts §5)."""

CONTACT_X_RANGE_MM = (-20.0, 5.6)
"""Where along the finger a contact can sit [mm]: the pad's back end to 0.8 R onto the tip."""
CONTACT_Y_MAX_MM = 5.0
"""How far across the finger a contact can sit [mm] (the contact normal stays within ~45 deg)."""


def skin_point_mm(x: float, y: float) -> tuple[float, float, float]:
    """The point of the skin's -z half at along-finger ``x`` and across ``y`` [mm]."""
    r2 = SKIN_RADIUS_MM * SKIN_RADIUS_MM - y * y - (x * x if x > 0.0 else 0.0)
    return x, y, -math.sqrt(r2)


def _project_to_skin(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Move each electrode along its normal to the skin surface [mm], shape (19, 3)."""
    out = np.empty_like(p)
    R = SKIN_RADIUS_MM
    for e in range(p.shape[0]):
        # electrodes with x > 0 face the spherical tip (their normals have n_x >= 0, so the
        # projection stays there); the others face the cylinder (n_x = 0)
        pa, na = (p[e], n[e]) if p[e, 0] > 0.0 else (p[e, 1:], n[e, 1:])
        aa, bb, cc = float(na @ na), float(pa @ na), float(pa @ pa) - R * R
        s = (-bb + math.sqrt(bb * bb - aa * cc)) / aa
        q = p[e] + s * n[e]
        out[e] = q
    return out


ELECTRODE_SKIN_MM = _project_to_skin(ELECTRODE_POS_MM, ELECTRODE_NORMALS)
"""Electrodes projected along their normals onto the skin [mm], shape (19, 3): where the
patch-to-electrode distance is measured."""


class ContactError(PourfeelError):
    """A grasp the fingertip contact model cannot represent (off the pad, bad geometry)."""


# --------------------------------------------------------------------------------------------
# Contact mechanics
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ContactParams(Params):
    """The two-fingertip grasp: squeeze, friction, where the contact sits, patch stiffness."""

    grip_force_n: float = param(
        20.0, lo=0.5, hi=235.0, unit="N",
        doc="squeeze: normal force of each fingertip on the object with no net load along x",
        source="Robotiq 2F-85 grip force 20-235 N (hardware-facts §4): its minimum; the held "
        "4-5 N cup needs ~3 N at mu = 1, so 20 N leaves margin for the pour torques",
    )
    friction_coeff: float = param(
        1.0, lo=0.05, hi=3.0, unit="1", doc="skin-object Coulomb friction coefficient",
        source="guess: silicone skin on a dry plastic/ceramic cup, ~0.8-1.5",
    )
    contact_x_mm: float = param(
        -6.0, lo=CONTACT_X_RANGE_MM[0], hi=CONTACT_X_RANGE_MM[1], unit="mm",
        doc="nominal contact location along the finger (BioTac x) with no grasp offset",
        source="design: middle of the pad, between the E17 and E18 rows, under E3/E13",
    )
    contact_y_mm: float = param(
        0.0, lo=-CONTACT_Y_MAX_MM, hi=CONTACT_Y_MAX_MM, unit="mm",
        doc="nominal contact location across the finger (BioTac y)",
        source="design: centred grasp",
    )
    effective_radius_mm: float = param(
        15.0, lo=1.0, hi=1000.0, unit="mm",
        doc="Hertz equivalent radius of the fingertip-object pair",
        source="crossed cylinders sqrt(R_tip R_cup) = sqrt(7 mm x ~35 mm)",
    )
    contact_modulus_mpa: float = param(
        1.64, lo=0.05, hi=100.0, unit="MPa",
        doc="effective modulus E* = E / (1 - nu^2) of the skin against a rigid object",
        source="NVlabs biotac_sim skin E = 1.476 MPa, nu = 0.3185 (hardware-facts §5)",
    )


class FingertipLoads(NamedTuple):
    """Loads on both fingertips (index 0 = finger 1, 1 = finger 2), as plain floats.

    A NamedTuple of floats because the world builds one every 10 ms; wrap fields in
    ``np.asarray`` for array work.

    Attributes:
        normal_n: normal force of the object on each skin [N], >= 0 (pressing along +z_bt).
        shear_n: tangential force of the object on each skin in BioTac (x, y) [N].
        torsion_nm: moment of the object on each skin about z_bt [N m].
        contact_m: contact point on each skin, BioTac core frame [m].
        patch_radius_m: Hertz contact patch radius [m].
        friction_usage: |shear| / (mu N) + |torsion| / (3 pi / 16 mu N a); > 1 means slip.
        slip: the contact slips (or has lost contact).
        finger_force_n: force of each finger on the object in the grasp frame [N].
    """

    normal_n: tuple[float, float]
    shear_n: tuple[tuple[float, float], tuple[float, float]]
    torsion_nm: tuple[float, float]
    contact_m: tuple[tuple[float, float, float], tuple[float, float, float]]
    patch_radius_m: tuple[float, float]
    friction_usage: tuple[float, float]
    slip: tuple[bool, bool]
    finger_force_n: tuple[tuple[float, float, float], tuple[float, float, float]]


def contact_location_mm(offset_along_m: float, offset_across_m: float,
                        params: ContactParams) -> tuple[tuple[float, float], tuple[float, float]]:
    """Contact (x, y) on each finger's skin [mm] for an object shifted by the grasp offsets.

    ``offset_along_m`` shifts the object along +z_grasp (toward the fingertips) and
    ``offset_across_m`` along +y_grasp, relative to the nominal grasp; the contact point is fixed
    on the object, so it moves over the skin by the same amount: +x_bt on both fingers; +y_bt on
    finger 1 and -y_bt on finger 2 (finger 2's y_bt is -y_grasp).

    Raises:
        ContactError: the contact would leave the fingertip pad.
    """
    x = params.contact_x_mm + 1000.0 * offset_along_m
    y1 = params.contact_y_mm + 1000.0 * offset_across_m
    y2 = params.contact_y_mm - 1000.0 * offset_across_m
    for y in (y1, y2):
        if not (CONTACT_X_RANGE_MM[0] <= x and abs(y) <= CONTACT_Y_MAX_MM
                and math.hypot(max(x, 0.0), y) <= CONTACT_X_RANGE_MM[1]):
            raise ContactError(
                f"grasp offsets (along {offset_along_m * 1000:.2f} mm, across "
                f"{offset_across_m * 1000:.2f} mm) put the contact at x = {x:.2f} mm, y = {y:.2f} mm"
                f" on the BioTac, off its pad; valid: {CONTACT_X_RANGE_MM[0]} <= x mm, |y| <= "
                f"{CONTACT_Y_MAX_MM} mm, and hypot(max(x, 0), y) <= {CONTACT_X_RANGE_MM[1]} mm")
    return (x, y1), (x, y2)


class FingertipGrasp:
    """One grasp's fixed contact geometry; :meth:`loads` splits a wrench over the fingertips.

    Build it once per grasp (the contact locations and patch constants do not change while the
    object is held) and call :meth:`loads` every control tick.

    Args:
        half_width_m: half the distance between the two contact points [m], in (0, 0.2).
        offset_along_m: object shift along +z_grasp from the nominal grasp [m].
        offset_across_m: object shift along +y_grasp from the nominal grasp [m].
        params: squeeze, friction and contact geometry (defaults if None).

    Raises:
        ContactError: a non-positive half width, or a contact off the fingertip pad.
    """

    __slots__ = ("params", "half_width_m", "contact_m", "constants", "_inv2h", "_k_patch", "_mu", "_g", "_lv",
                 "_split")

    def __init__(self, half_width_m: float, offset_along_m: float = 0.0,
                 offset_across_m: float = 0.0, params: ContactParams | None = None) -> None:
        p = params if params is not None else ContactParams()
        if not 0.0 < half_width_m < 0.2:
            raise ContactError(f"half_width_m = {half_width_m} m; valid: 0 < half_width_m < 0.2 m")
        self.params = p
        self.half_width_m = float(half_width_m)
        (x1, y1), (x2, y2) = contact_location_mm(offset_along_m, offset_across_m, p)
        c1, c2 = skin_point_mm(x1, y1), skin_point_mm(x2, y2)
        self.contact_m = (tuple(1e-3 * v for v in c1), tuple(1e-3 * v for v in c2))
        """Contact point on each skin, BioTac core frame [m]."""
        self._inv2h = 0.5 / self.half_width_m
        self._k_patch = 3.0 * p.effective_radius_mm * 1e-3 / (4.0 * p.contact_modulus_mpa * 1e6)
        self._mu = p.friction_coeff
        self._g = p.grip_force_n
        self.constants = np.array([self._g, self._inv2h, self._mu, self._k_patch, *self.contact_m[0],
                                   *self.contact_m[1]])
        """The split's constants as :func:`pourfeel.sim.kernels.grasp_split` takes them, shape (10,)."""
        self._lv = np.zeros(2 * kernels.LOAD_FIELDS)
        self._split = kernels.kernel("grasp_split")

    def loads(self, force_n: np.ndarray | tuple[float, float, float],
              torque_nm: np.ndarray | tuple[float, float, float]) -> FingertipLoads:
        """Split the wrench the gripper applies to the held object over the two fingertips.

        Two point contacts at x = -h (finger 1) and x = +h (finger 2) of the grasp frame:

        * normal: N1 = G + F_x / 2, N2 = G - F_x / 2 (the squeeze G plus/minus half of F_x);
        * tangential: each finger carries half of F_y and F_z, plus the differential shear
          that reacts T_y and T_z about the origin: f1z - f2z = T_y / h, f2y - f1y = T_z / h;
        * torsion: T_x (about the closing axis) is shared equally by the two patches;
        * friction: usage = |f_t| / (mu N) + |m| / (3 pi / 16 mu N a) (linear interaction of
          the shear and torsion limits of a Hertz patch); > 1 flags slip. N <= 0 (F_x beyond
          the squeeze) flags lost contact: N is clipped to 0 and that finger carries nothing.

        Args:
            force_n: force the gripper applies to the object, grasp frame [N], shape (3,).
            torque_nm: moment the gripper applies to the object about the grasp origin
                [N m], shape (3,).

        Returns:
            Both fingertips' loads in their BioTac frames (see :class:`FingertipLoads`).
        """
        if type(force_n) is np.ndarray:
            force_n = force_n.tolist()
        if type(torque_nm) is np.ndarray:
            torque_nm = torque_nm.tolist()
        fx, fy, fz = force_n
        tx, ty, tz = torque_nm
        self._split(float(fx), float(fy), float(fz), float(tx), float(ty), float(tz), self.constants, self._lv)
        return loads_from_vector(self._lv, self.contact_m)


def loads_from_vector(lv: np.ndarray, contact_m: tuple | None = None) -> FingertipLoads:
    """The :class:`FingertipLoads` of a loads vector (:func:`pourfeel.sim.kernels.grasp_split`'s layout)."""
    v = lv.tolist()
    b = kernels.LOAD_FIELDS
    if contact_m is None:
        contact_m = (tuple(v[4:7]), tuple(v[b + 4:b + 7]))
    return FingertipLoads(  # positional: half the cost of keywords, in field order
        (v[0], v[b]), ((v[1], v[2]), (v[b + 1], v[b + 2])), (v[3], v[b + 3]), contact_m, (v[7], v[b + 7]),
        (v[8], v[b + 8]), (v[9] != 0.0, v[b + 9] != 0.0), ((v[10], v[11], v[12]), (v[b + 10], v[b + 11], v[b + 12])),
    )


def loads_to_vector(loads: FingertipLoads, out: np.ndarray | None = None) -> np.ndarray:
    """The loads vector (:func:`pourfeel.sim.kernels.grasp_split`'s layout) of ``loads``."""
    out = np.zeros(2 * kernels.LOAD_FIELDS) if out is None else out
    b = kernels.LOAD_FIELDS
    for f in range(2):
        o = b * f
        out[o] = loads.normal_n[f]
        out[o + 1], out[o + 2] = loads.shear_n[f]
        out[o + 3] = loads.torsion_nm[f]
        out[o + 4:o + 7] = loads.contact_m[f]
        out[o + 7] = loads.patch_radius_m[f]
        out[o + 8] = loads.friction_usage[f]
        out[o + 9] = 1.0 if loads.slip[f] else 0.0
        out[o + 10:o + 13] = loads.finger_force_n[f]
    return out


def grasp_contact_loads(force_n: np.ndarray | tuple[float, float, float],
                        torque_nm: np.ndarray | tuple[float, float, float],
                        half_width_m: float, offset_along_m: float = 0.0,
                        offset_across_m: float = 0.0,
                        params: ContactParams | None = None) -> FingertipLoads:
    """One-shot :meth:`FingertipGrasp.loads` (build a :class:`FingertipGrasp` to reuse it)."""
    return FingertipGrasp(half_width_m, offset_along_m, offset_across_m, params).loads(
        force_n, torque_nm)


# --------------------------------------------------------------------------------------------
# Electrodes
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BioTacParams(Params):
    """Transduction of fingertip loads into the 19 impedance electrodes, for both BioTacs.

    SynTouch publishes no electrode transfer function; the defaults are reasoned so that a
    20 N grasp moves the electrodes under the patch by a few hundred counts and the 2-3 N
    weight change of a pour by tens to ~100 counts (the paper's Fig. 5 scale).
    """

    unit_seed: int = param(
        11, lo=0, doc="which physical pair: seeds per-electrode baselines and gains",
        source="design: per-unit properties stay fixed across trials of one world",
    )
    baseline_range_counts: tuple[float, float] = param(
        (2000.0, 3500.0), lo=0.0, hi=4095.0, unit="counts",
        doc="range of the per-electrode resting counts (uniform per electrode, per unit)",
        source="assumption: resting electrodes sit mid-range of the 12-bit ADC, leaving room for the drop under load",
    )
    counts_per_mm: float = param(
        700.0, lo=0.0, hi=5000.0, unit="counts/mm",
        doc="count change per mm of skin compression over an electrode (small-signal)",
        source="guess: full fluid gap (~1.9 mm) ~ 1300 counts, a third of the ADC range",
    )
    gain_spread: float = param(
        0.15, lo=0.0, hi=0.5, unit="1",
        doc="std of the per-electrode gain around 1 (per unit)",
        source="guess: electrode area and fluid-gap tolerances",
    )
    saturation_mm: float = param(
        1.5, lo=0.05, hi=5.0, unit="mm",
        doc="compression scale at which the response saturates (skin bottoms out on the core)",
        source="fluid gap over the electrodes ~1.9 mm (skin 7.0 mm vs electrodes 5.08 mm)",
    )
    normal_stiffness_n_per_mm: float = param(
        12.0, lo=0.1, hi=1000.0, unit="N/mm",
        doc="normal load per mm of peak skin compression for a point-like patch",
        source="guess: fluid-filled fingertip, a few mm indentation at 20-30 N",
    )
    kernel_mm: float = param(
        2.5, lo=0.2, hi=20.0, unit="mm",
        doc="reach of the skin compression to an electrode ~1.9 mm below (Gaussian std)",
        source="guess: of the order of the fluid-layer depth plus skin thickness",
    )
    shear_stiffness_n_per_mm: float = param(
        2.0, lo=0.05, hi=1000.0, unit="N/mm",
        doc="tangential load per mm the skin (and the patch on it) slides over the core",
        source="guess: soft silicone skin over fluid; ~1 mm at 2 N",
    )
    max_skin_shift_mm: float = param(
        3.0, lo=0.1, hi=20.0, unit="mm",
        doc="largest slide of the skin over the core (the shear shift saturates smoothly there)",
        source="guess: the skin is bonded to the core at its rim; a few mm of travel",
    )
    skew_mm_per_n: float = param(
        0.1, lo=0.0, hi=5.0, unit="mm/N",
        doc="extra compression per N of shear on an electrode whose normal faces the shear",
        source="guess: fluid pushed ahead of the dragged skin",
    )
    skew_kernel_mm: float = param(
        6.0, lo=0.2, hi=50.0, unit="mm",
        doc="reach of the shear-driven fluid redistribution (Gaussian std)",
        source="guess: about the pad's half length",
    )
    film_law_share: float = param(
        1.0, lo=0.0, hi=1.0, unit="1",
        doc="share of each electrode's transduction that follows the fluid-film impedance law "
        "(its sensitivity set by its resting compression) instead of the tanh saturation; 0: off",
        source="the electrode impedance spans 5-1000 kOhm over 0.1-30 N (Wettels et al. 2008, "
        "hardware-facts §5): steep in the film thickness, not a gentle saturation; the paper's "
        "1-2 mm grasp sensitivity (Fig. 5). guess: default, switched on by the calibration (docs/calibration.md), 1.0 (0 keeps the old model)",
    )
    film_closure_mm: float = param(
        0.9, lo=0.05, hi=5.0, unit="mm",
        doc="modelled compression at which the fluid film over an electrode closes (the skin "
        "touches it); used only with film_law_share > 0",
        source="guess: below the 1.9 mm gap (skin 7.0 mm vs electrodes 5.08 mm, hardware-facts §5) "
        "because the modelled compression is the patch's indentation blurred over kernel_mm; "
        "puts the electrodes under a 20 N patch (0.55-0.8 mm) in the steep part",
    )
    divider_ratio: float = param(
        10.0, lo=0.1, hi=1000.0, unit="1",
        doc="reference impedance of the readout's divider over an electrode's resting impedance "
        "(sets how sharply the sensitivity peaks as the film closes); film law only",
        source="guess: the channel reads the impedance as a 0-3.3 V level (SynTouch sheet, "
        "hardware-facts §5); a reference well above the resting impedance",
    )
    impedance_range: float = param(
        200.0, lo=2.0, hi=1.0e5, unit="1",
        doc="largest over resting electrode impedance (the closed film's limit); film law only",
        source="5-1000 kOhm over 0.1-30 N (Wettels et al. 2008, hardware-facts §5): 200",
    )
    shear_lever_mm: float = param(
        2.5, lo=0.0, hi=10.0, unit="mm",
        doc="height of the skin surface, where the shear acts, over the core the pressure is read "
        "on: the moment shear * lever moves the pressure centre by moment / N along the shear; 0: off",
        source="fluid gap 1.9 mm (skin 7.0 mm vs electrodes 5.08 mm, hardware-facts §5) plus part "
        "of the skin; guess: default, switched on by the calibration (docs/calibration.md), 2.5",
    )
    creep_fraction: float = param(
        0.3, lo=0.0, hi=0.9, unit="1",
        doc="share of the skin compression that follows a load change only slowly (creep)",
        source="viscoelastic silicone skin over fluid: a standard-linear-solid split; elastomer "
        "pads creep by tens of per cent over seconds (assumption; SynTouch publishes none)",
    )
    creep_time_s: float = param(
        2.5, lo=0.01, hi=60.0, unit="s",
        doc="relaxation time of the slow (creep) part of the skin compression",
        source="assumption: seconds, like silicone elastomer creep at fingertip loads",
    )
    noise_counts: float = param(
        3.0, lo=0.0, hi=100.0, unit="counts", doc="white noise std per 100 Hz sample",
        source="SynTouch sheet: 3.2 mV resolution of the impedance channel (~1 count, hardware-facts §5); a few counts of noise assumed",
    )
    offset_std_counts: float = param(
        15.0, lo=0.0, hi=500.0, unit="counts",
        doc="per-trial offset of each electrode (temperature, skin re-seating), std",
        source="guess; removed by the 1 s baseline",
    )
    drift_rate_std_counts_per_s: float = param(
        0.4, lo=0.0, hi=50.0, unit="counts/s",
        doc="per-trial thermal drift rate, std (common to a sensor, plus half that per electrode)",
        source="guess: ~10 counts over a 25 s pour as the fingertip warms; calibrated from 0.5: with the "
        "film law on it sets the Tactile and Multimodal offline MSEs (docs/calibration.md)",
    )

    @classmethod
    def ideal(cls, **overrides: object) -> BioTacParams:
        """No noise, offsets, drift or gain spread (quantisation stays)."""
        base = cls(gain_spread=0.0, noise_counts=0.0, offset_std_counts=0.0,
                   drift_rate_std_counts_per_s=0.0, creep_fraction=0.0)
        return replace(base, **overrides) if overrides else base

    def validate(self) -> None:
        lo, hi = self.baseline_range_counts
        if lo > hi:
            raise ConfigError(
                f"BioTacParams.baseline_range_counts = {self.baseline_range_counts}: the low end "
                "must not exceed the high end")


_NOISE_ROWS = 400
"""100 Hz samples of noise drawn at once (4 s)."""

_DRIFT_UPDATE_S = 0.05
"""The drift term is refreshed every 50 ms (it moves < 0.05 counts meanwhile)."""


def _electrode_table() -> np.ndarray:
    """Per electrode (19, 6): -2 p (its skin point [mm]), |p|^2, and its normal's (x, y).

    With a patch centre c and a Gaussian of variance s2 the exponent -|p - c|^2 / (2 s2) is
    ``s (-2 p . c) + s |c|^2 + s |p|^2`` with s = -1 / (2 s2): linear in these columns.
    """
    P = ELECTRODE_SKIN_MM
    return np.ascontiguousarray(np.column_stack([-2.0 * P, (P * P).sum(axis=1), ELECTRODE_NORMALS[:, :2]]))


_Q = _electrode_table()


def film_constants(p: BioTacParams) -> np.ndarray:
    """The BioTac kernels' constants ``K`` (:data:`pourfeel.sim.kernels.BT_K_SIZE`) of ``p``."""
    K = np.zeros(kernels.BT_K_SIZE)
    K[:8] = (1.0 / p.shear_stiffness_n_per_mm, p.max_skin_shift_mm, p.kernel_mm ** 2, p.skew_kernel_mm ** 2,
             p.kernel_mm ** 2 / (p.normal_stiffness_n_per_mm * p.saturation_mm), p.skew_mm_per_n / p.saturation_mm,
             p.creep_fraction, p.creep_time_s)
    eps = 1.0 / p.impedance_range
    rho = p.divider_ratio
    fs0 = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * eps * eps))  # the film's smooth floor at rest
    v0 = 1.0 / (1.0 + rho * fs0)
    K[8:14] = (p.film_law_share, p.saturation_mm / p.film_closure_mm, rho, 4.0 * eps * eps, v0, 1.0 / (1.0 - v0))
    K[14] = p.shear_lever_mm
    return K


def transduction(v: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Share of an electrode's full scale its reading drops for compression ``v`` (saturation units).

    ``tanh(v)`` alone with the film law off (``K[8] == 0``); otherwise mixed with the film law:
    the film left over the electrode is ``f = 1 - v / closure`` (floored smoothly at ``eps`` =
    1 / impedance_range), its impedance ~ 1 / f, read through a divider with reference ratio
    rho: ``V = 1 / (1 + rho f)``, scaled to 0 at rest and 1 when closed.
    """
    t = np.tanh(v)
    share = K[8]
    if share == 0.0:
        return t
    f = 1.0 - v * K[9]
    fs = 0.5 * (f + np.sqrt(f * f + K[11]))
    return (1.0 - share) * t + share * ((1.0 / (1.0 + K[10] * fs) - K[12]) * K[13])


class BioTacPair:
    """Both fingertips' 19 impedance electrodes at 100 Hz, 12-bit counts.

    ``sample(t, loads)`` gives the reading for the loads of :func:`grasp_contact_loads` (or
    ``None``: nothing touches the skin). Per-unit baselines and gains come from
    ``params.unit_seed``; per-trial offsets, drift rates and noise from ``rng``. The skin creeps:
    ``creep_fraction`` of the compression follows a load change with ``creep_time_s`` (a
    standard linear solid), so a sample depends on the load history, not only on the load.
    :meth:`response` is the steady (fully crept) response.
    """

    def __init__(self, params: BioTacParams, rng: np.random.Generator) -> None:
        self.params = params
        p = params
        unit = np.random.default_rng(p.unit_seed)
        noise_rng, trial_rng = rng.spawn(2)
        shape = (N_FINGERS, N_ELECTRODES)
        lo, hi = p.baseline_range_counts
        self.rest_counts = unit.uniform(lo, hi, size=shape)
        """Per-unit resting counts of each electrode, shape (2, 19)."""
        self.gain = np.clip(1.0 + p.gain_spread * unit.standard_normal(shape), 0.3, 2.0)
        """Per-unit electrode gains, shape (2, 19)."""
        self.offset_counts = p.offset_std_counts * trial_rng.standard_normal(shape)
        """Per-trial offsets, shape (2, 19)."""
        sd = p.drift_rate_std_counts_per_s
        self.drift_rate = (sd * trial_rng.standard_normal((N_FINGERS, 1))
                           + 0.5 * sd * trial_rng.standard_normal(shape))
        """Per-trial drift rates [counts/s], shape (2, 19)."""
        self._gk = self.gain * (p.counts_per_mm * p.saturation_mm)
        # +0.5 so that truncation toward zero in astype rounds to the nearest count
        base = self.rest_counts + self.offset_counts + 0.5
        sn = p.noise_counts

        def draw(_k0: int) -> np.ndarray:
            if sn > 0.0:
                return base + sn * kernels.standard_normal(noise_rng, (_NOISE_ROWS, *shape))
            return np.broadcast_to(base, (_NOISE_ROWS, *shape)).copy()

        self._rows = RowStream(draw)
        self._drift_t = 0.0
        self._drift_now = np.zeros(shape)
        # the kernels' constants and state (pourfeel.sim.kernels.compression / electrodes)
        self._K = film_constants(p)
        self._u = np.zeros(shape)
        # creep: the skin's slow compression state, started at the first contact as if the
        # load had been held long (the grasp is minutes old when the pour starts)
        self._slow = np.zeros(shape)
        self._creep_state = np.zeros(2)  # time of the last sample, slow state valid
        self._lv = np.zeros(2 * kernels.LOAD_FIELDS)
        self._compress = kernels.kernel("compression")
        self._kernel = kernels.kernel("electrodes")

    def _compression(self, lv: np.ndarray) -> np.ndarray:
        """Skin compression over each electrode in units of ``saturation_mm``, shape (2, 19)."""
        u = np.empty((N_FINGERS, N_ELECTRODES))
        self._compress(lv, _Q, self._K, u)
        return u

    def response(self, loads: FingertipLoads | None) -> np.ndarray:
        """Noise-free count *decrease* of each electrode from its resting value, shape (2, 19).

        Smooth in the loads (no quantisation); the reading is baseline - response.
        """
        if loads is None:
            return np.zeros((N_FINGERS, N_ELECTRODES))
        return self._gk * transduction(self._compression(loads_to_vector(loads)), self._K)

    def sample(self, t: float, loads: FingertipLoads | None) -> np.ndarray:
        """One 100 Hz reading of both BioTacs.

        Args:
            t: sample time [s] (drives the thermal drift, zero at t = 0 and refreshed every
                50 ms).
            loads: fingertip loads from :func:`grasp_contact_loads`, or None for no contact.

        Returns:
            Electrode counts, shape (2, 19), dtype int16, integers in [0, 4095].
        """
        return self.sample_vector(t, None if loads is None else loads_to_vector(loads, self._lv))

    def sample_vector(self, t: float, lv: np.ndarray | None) -> np.ndarray:
        """:meth:`sample` for loads given as a loads vector (:func:`pourfeel.sim.kernels.grasp_split`),
        or None for no contact."""
        if not t >= 0.0:
            raise SensorInputError(f"BioTac sample time must be >= 0 s, got {t}")
        if abs(t - self._drift_t) > _DRIFT_UPDATE_S:
            self._drift_now = self.drift_rate * t
            self._drift_t = t
        rows = self._rows
        pos = rows._pos  # inlined fast path of RowStream.take
        buf = rows._buf
        if pos < buf.shape[0]:
            rows._pos = pos + 1
        else:
            buf, pos = rows.take(1), 0
        out = np.empty((N_FINGERS, N_ELECTRODES), dtype=np.int16)
        contact = lv is not None
        self._kernel(lv if contact else self._lv, contact, float(t), buf, pos, self._drift_now, self._gk, _Q,
                     self._K, self._u, self._slow, self._creep_state, out)
        return out


class PatternChange(NamedTuple):
    """How a second electrode recording differs from a first (see :func:`pattern_change`).

    Attributes:
        rest_mean_counts: mean over the electrodes of |resting level difference| [counts].
        rest_max_counts: largest |resting level difference| [counts].
        response_rms_counts: RMS of the baseline-removed response of each recording [counts].
        diff_rms_counts: RMS of r_b - r_a, the baseline-removed responses' difference [counts].
        rel_l2: ||r_b - r_a|| / ||r_a|| of the baseline-removed responses over the window.
        amplitude_corr: correlation over the electrodes of the two recordings' mean responses.
    """

    rest_mean_counts: float
    rest_max_counts: float
    response_rms_counts: tuple[float, float]
    diff_rms_counts: float
    rel_l2: float
    amplitude_corr: float


def pattern_change(a: np.ndarray, b: np.ndarray, n_rest: int, window: slice | None = None) -> PatternChange:
    """Resting-level change and baseline-removed response difference of two electrode recordings.

    Each recording's baseline is the mean of its first ``n_rest`` samples (the estimators'
    1 s baseline at 100 Hz), removed from every sample; the responses are compared over
    ``window`` (default: every sample after the baseline; the shorter recording's length).

    Args:
        a, b: electrode counts, shape ``(n, ...)`` (e.g. ``(n, 2, 19)``), same trailing shape.
        n_rest: samples of the baseline, >= 1.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape[1:] != b.shape[1:]:
        raise ValueError(f"recordings of different shapes {a.shape} and {b.shape}")
    n = min(len(a), len(b))
    if not 1 <= n_rest < n:
        raise ValueError(f"n_rest = {n_rest}; valid: 1 <= n_rest < {n} (the shorter recording's length)")
    ra, rb = a[:n] - a[:n_rest].mean(axis=0), b[:n] - b[:n_rest].mean(axis=0)
    w = window if window is not None else slice(n_rest, n)
    pa, pb = ra[w].reshape(len(ra[w]), -1), rb[w].reshape(len(rb[w]), -1)
    rest = np.abs(b[:n_rest].mean(axis=0) - a[:n_rest].mean(axis=0))
    na = float(np.linalg.norm(pa))
    ma, mb = pa.mean(axis=0), pb.mean(axis=0)
    corr = float(np.corrcoef(ma, mb)[0, 1]) if ma.std() > 0.0 and mb.std() > 0.0 else math.nan
    return PatternChange(float(rest.mean()), float(rest.max()),
                         (float(np.sqrt((pa ** 2).mean())), float(np.sqrt((pb ** 2).mean()))),
                         float(np.sqrt(((pb - pa) ** 2).mean())),
                         float(np.linalg.norm(pb - pa)) / na if na > 0.0 else math.inf, corr)
