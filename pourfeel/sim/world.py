"""The simulated pouring cell: arm physics, the liquid, the sensors, one 10 ms tick at a time.

Two models of the same cell exist side by side:

* the **true** model (what the world simulates): link masses and centres of mass perturbed from
  the published values (``truth``), the grasp perturbed per trial by up to +-1 mm (the fixture
  tolerance) and by the arm's repeatability, sensors with their gains,
  offsets, drift, ripple, friction; the joint angles and velocities the robot reports may carry
  noise and encoder steps (docs/calibration.md) while the physics keeps the true ones;
* the **nominal** model (what the estimator side knows): the published parameters and the
  nominal grasp. :meth:`SimCell.nominal_model` is what kinematics and ground truth use.

One tick (10 ms): the wrist command passes the servo lag and the wrist speed/acceleration
limits and moves the wrist joint's position target; MuJoCo integrates the arm (position servos
plus a gravity feed-forward computed once from the nominal model, as the arm's own controller
would); the liquid advances with the container's tilt and the lip's pose; its mass and moving
centre of mass load the held side of the arm; the three sensors sample their streams.

The transfer phases (rest -> fixture -> grasp -> lift -> pour pose, and back) follow the
pre-programmed waypoints kinematically: nothing is measured or poured there, and simulating
them through contact would only cost time. The pour itself, from the settled pour pose to the
container upright again, is simulated dynamically.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from functools import cache, lru_cache, partial
from typing import NamedTuple

import mujoco
import numpy as np

from pourfeel.config import Params, apply_overrides, load_toml, param
from pourfeel.errors import ConfigError
from pourfeel.robot.base import N_ELECTRODES, N_FINGERS, N_JOINTS, WRIST_JOINT, SensorSnapshot
from pourfeel.sim import biotac as _biotac
from pourfeel.sim import kernels
from pourfeel.sim import sensors as _sensors
from pourfeel.sim.arm import ArmPerturbation, PerturbationParams
from pourfeel.sim.arms import ARM_NAMES, ArmChoiceParams, arm_spec, check_arm_name, joint_names_in
from pourfeel.sim.bending import JointBending
from pourfeel.sim.biotac import BioTacPair, BioTacParams, ContactParams, FingertipGrasp
from pourfeel.sim.container import Container, ContainerParams
from pourfeel.sim.ik import waypoints
from pourfeel.sim.liquid import Liquid, LiquidParams, ReceiverGeometry
from pourfeel.sim.scene import (
    GRASP_NAMES,
    CellParams,
    GraspParams,
    HeldCupParams,
    build_cell_mjcf,
    resolve_grasp,
    resolve_location,
)
from pourfeel.sim.sensors import (
    ForceTorquePlate,
    FTPlateParams,
    JointTorqueSensors,
    TorqueSensorParams,
)
from pourfeel.units import GRAVITY, WATER_DENSITY, m3_to_ml, ml_to_m3


@dataclass(frozen=True)
class RobotParams(Params):
    """How the simulated arm executes commands."""

    control_period_s: float = param(0.01, lo=0.001, hi=0.05, unit="s", doc="control tick",
                                    source="paper: the controller runs every 10 ms (BioTac 100 Hz)")
    wrist_speed_limit: float = param(1.2218, lo=0.01, hi=3.0, unit="rad/s", doc="wrist joint speed limit",
                                     source="Gen3 small actuator 70 deg/s (URDF velocity 1.2218)")
    wrist_accel_limit: float = param(9.5, lo=0.1, hi=50.0, unit="rad/s^2", doc="wrist joint acceleration limit",
                                     source="Kortex MoveIt hard_joint_limits J5-7: 9.5 rad/s^2")
    wrist_servo_kp: float = param(200.0, lo=1.0, hi=1e5, unit="N m/rad", doc="wrist (joint_7) position servo stiffness",
                                  source="~300 rad/s for the wrist's ~0.0023 kg m^2 (gripper, cup, water): a "
                                  "5 ms servo, stable at the 2 ms physics step")
    wrist_servo_kv: float = param(1.0, lo=0.0, hi=1e4, unit="N m s/rad", doc="wrist position servo damping",
                                  source="damping ratio ~0.7 for that inertia and stiffness")
    command_lag_s: float = param(0.03, lo=0.0, hi=0.5, unit="s",
                                 doc="first-order lag of a wrist velocity command before the servo acts",
                                 source="high-level joint speed commands run at 40 Hz (25 ms) on the Gen3 "
                                 "(ros_kortex #83) plus the actuator's own loop")
    grasp_perturbation_m: float = param(0.001, lo=0.0, hi=0.005, unit="m",
                                        doc="source container fixture tolerance: per-trial uniform grasp error "
                                        "bound, along the finger and in height",
                                        source="paper §IV: 'the source container fixture tolerance is 1mm'")
    grasp_repeatability_m: float = param(
        0.001, lo=0.0, hi=0.005, unit="m",
        doc="arm position repeatability at the grasp (ISO 9283 RP: mean + 3 std of the distance from the mean "
        "pose), a per-trial isotropic 3-D Gaussian error independent of the fixture's, per-axis std "
        "RP / 3.616; the closing-axis part is removed by the centring gripper, the vertical part changes "
        "the grasp height; 0: off",
        source="paper §IV: the arm's repeatability 'can be considered to be 1mm at best' (Kinova's figure "
        "for the fixed-base arm); assumption: that figure read as ISO 9283 RP; default, switched on by the calibration (docs/calibration.md), 0.001 m")
    joint_angle_resolution_rad: float = param(
        9.6e-5, lo=0.0, hi=0.01, unit="rad",
        doc="step of the measured joint angles the robot reports (encoder quantisation; 0: exact)",
        source="guess: Kortex reports each actuator's position as a float in degrees (hardware-facts §2-3) "
        "and no resolution is published; default, switched on by the calibration (docs/calibration.md), 9.6e-5 rad (360/2^16 deg: a 16-bit absolute "
        "output encoder)")
    joint_angle_noise_std_rad: float = param(
        5e-5, lo=0.0, hi=0.01, unit="rad",
        doc="white noise on each measured joint angle, per control tick, before the quantisation (0: off)",
        source="guess: no figure is published; default, switched on by the calibration (docs/calibration.md), 5e-5 rad (0.003 deg, about half the "
        "proposed encoder step)")
    joint_velocity_resolution_radps: float = param(
        0.0017, lo=0.0, hi=0.1, unit="rad/s",
        doc="step of the measured joint velocities the robot reports (0: exact)",
        source="guess: Kortex reports velocity as a float in deg/s (hardware-facts §2); default, switched on by the calibration (docs/calibration.md), "
        "0.0017 rad/s (0.1 deg/s)")
    joint_velocity_noise_std_radps: float = param(
        0.003, lo=0.0, hi=0.1, unit="rad/s",
        doc="white noise on each measured joint velocity, per control tick, before the quantisation (0: off)",
        source="guess: the actuator estimates velocity from its encoders (a 1 kHz difference of a 16-bit "
        "encoder steps by 0.096 rad/s, so it must be filtered); default, switched on by the calibration (docs/calibration.md), 0.003 rad/s (0.17 deg/s)")
    command_jitter_s: float = param(
        0.002, lo=0.0, hi=0.009, unit="s",
        doc="per-tick delay, uniform in [0, this], before a new wrist command reaches the servo; the previous "
        "command acts meanwhile (must be below the control tick; 0: off)",
        source="Kortex's ActuatorFeedback reports a communication jitter jitter_comm [us] (KAPI "
        "ActuatorFeedback.md) and a cyclic Refresh blocks ~2 ms (Kinova-kortex2_Gen3_G3L #96); guess: "
        "uniform 0..2 ms, default, switched on by the calibration (docs/calibration.md), 0.002 s (the 40 Hz loop's mean delay is in command_lag_s)")
    settle_s: float = param(0.5, lo=0.0, hi=5.0, unit="s", doc="dynamic settling at the pour pose before sensing",
                            source="lets the servo transients decay")
    transfer_speed: float = param(0.6, lo=0.05, hi=1.2, unit="rad/s", doc="joint speed of waypoint transfers",
                                  source="below the Kortex default joint limits")


HELD_CUP_FIELDS = {"inner_radius": "inner_radius_m", "inner_height": "inner_height_m",
                   "wall": "wall_thickness_m", "empty_mass": "empty_mass_kg"}
"""``cell.cup`` field -> the ``source_container`` field it is derived from."""


@dataclass(frozen=True)
class WorldConfig(Params):
    """Every world and sensor parameter. Override any of them with a TOML file (``--world``)."""

    arm: ArmChoiceParams = ArmChoiceParams()
    cell: CellParams = CellParams()
    source_container: ContainerParams = ContainerParams()
    liquid: LiquidParams = LiquidParams()
    torque_sensors: TorqueSensorParams = TorqueSensorParams()
    ft_plate: FTPlateParams = FTPlateParams()
    biotac: BioTacParams = BioTacParams()
    contact: ContactParams = ContactParams()
    truth: PerturbationParams = PerturbationParams()
    robot: RobotParams = RobotParams()
    truth_seed: int = param(7, lo=0, hi=2**31 - 1,
                            doc="seed of the true model's deviation from the nominal one (fixed per robot)",
                            source="one robot: its masses and sensor gains do not change between trials")
    robot_seed: int = param(-1, lo=-1, hi=2**31 - 1,
                            doc="draws a whole robot (true masses and COMs, sensor units, error magnitudes; "
                            "docs/population.md); the file's other keys win over the draw; -1: the default robot",
                            source="design: a population of robots tells a method's property from one draw's")

    def validate(self) -> None:
        ratio = self.robot.control_period_s / self.cell.arm.timestep
        if self.robot.command_jitter_s >= self.robot.control_period_s:
            raise ConfigError(f"robot.command_jitter_s = {self.robot.command_jitter_s} s must be below "
                              f"robot.control_period_s = {self.robot.control_period_s} s (a command is delayed "
                              "within its own tick)")
        if abs(ratio - round(ratio)) > 1e-6:
            raise ConfigError(f"cell.arm.timestep = {self.cell.arm.timestep} s must divide robot.control_period_s "
                              f"= {self.robot.control_period_s} s into whole steps (e.g. 0.001 or 0.002)")
        # One source of truth: the arm model's cup is derived from [source_container] whenever a
        # world is made (defaults, overrides, copies); the cell then validates its grasps on it.
        object.__setattr__(self, "cell", dataclasses.replace(self.cell, cup=self._held_cup()))
        if self.arm.name != "gen3":  # the Gen3's grasps are checked by CellParams itself
            spec = arm_spec(self.arm)
            for name in GRASP_NAMES:
                spec.check_grasp(self.arm, self.cell, getattr(self.cell.grasps, name), f"cell.grasps.{name}")

    def _held_cup(self) -> HeldCupParams:
        sc = self.source_container
        try:
            return HeldCupParams(**{a: getattr(sc, b) for a, b in HELD_CUP_FIELDS.items()})
        except ConfigError as exc:
            msg = str(exc)
            for a, b in HELD_CUP_FIELDS.items():
                msg = msg.replace(f"HeldCupParams.{a} ", f"source_container.{b} ")
            raise ConfigError(f"{msg} (the range the gripper and the arm model can hold)") from None


def load_world(path: str | None, arm: str | None = None) -> WorldConfig:
    """The default world, with the overrides of a TOML file applied (``None``: defaults).

    Args:
        path: world TOML file, or ``None``.
        arm: ``--arm``: the arm (one of :data:`~pourfeel.sim.arms.ARM_NAMES`), overriding the
            file's ``[arm] name``; ``None`` keeps the file's (default ``"gen3"``).
    """
    if arm is not None:
        check_arm_name(arm)
    cfg = WorldConfig()
    if path is None:
        return cfg if arm is None else apply_overrides(cfg, {"arm": {"name": arm}})
    raw = load_toml(path, allow_empty=False)
    if arm is not None:
        section = raw.get("arm", {})
        if not isinstance(section, dict):
            raise ConfigError(f"{path}: 'arm' is a section; give it as an [arm] table with name = one of "
                              f"{list(ARM_NAMES)}")
        raw = {**raw, "arm": {**section, "name": arm}}
    _refuse_other_arms_sections(path, raw)
    if "cell" in raw and isinstance(raw["cell"], dict) and "cup" in raw["cell"]:
        raise ConfigError(f"{path}: the cup's geometry and mass live in [source_container], not [cell.cup]; "
                          "valid keys there: inner_radius_m, inner_height_m, profile_z_m, profile_r_m, "
                          "wall_thickness_m, empty_mass_kg")
    cfg = apply_overrides(cfg, raw, source=path)
    if cfg.robot_seed != -1:  # the drawn robot, then the file's own keys on top of it
        from pourfeel.sim.population import draw_robot

        if cfg.arm.name != "gen3":
            raise ConfigError(f"{path}: robot_seed draws a Gen3 robot; the file's arm is {cfg.arm.name!r}")
        cfg = apply_overrides(draw_robot(WorldConfig(), cfg.robot_seed), raw, source=path)
    return cfg


_GEN3_ONLY = {"torque_sensors": "arm.fr3_torque_sensors", "cell.gripper": "arm.franka_hand",
              "robot.wrist_speed_limit": "arm.fr3.dq_max", "robot.wrist_accel_limit": "arm.fr3.ddq_max",
              "robot.command_lag_s": "arm.fr3.command_lag_s", "cell.poses.rest_q": "arm.fr3.rest_q",
              "cell.poses.pour_yaw": "arm.fr3.pour_yaw", "cell.poses.fixture_yaw": "arm.fr3.fixture_yaw",
              "cell.arm.torque_limit_large": "arm.fr3.tau_max", "cell.arm.torque_limit_small": "arm.fr3.tau_max",
              **{f"cell.arm.{k}": "nothing: the FR3's servo gains come from franky-sim's fr3.xml"
                 for k in ("kp_large", "kv_large", "kp_small", "kv_small", "bracelet", "armature", "damping")}}
"""World keys that only the Gen3 reads -> where the FR3's counterpart lives."""


def _refuse_other_arms_sections(path: str, raw: dict) -> None:
    """A world file for the FR3 that sets a Gen3-only key would be silently ignored: refuse it."""
    section = raw.get("arm")
    name = section.get("name", "gen3") if isinstance(section, dict) else "gen3"
    if name == "gen3" or name not in ARM_NAMES:  # a bad name: apply_overrides lists the valid ones
        return
    for key, instead in _GEN3_ONLY.items():
        node: object = raw
        for part in key.split("."):
            node = node.get(part) if isinstance(node, dict) else None
        if node is not None:
            raise ConfigError(f"{path}: {key} is the Gen3's setting, which the {name} arm does not read; "
                              f"set {instead}" + ("" if instead.startswith("nothing") else " instead"))


@lru_cache(maxsize=32)
def _compiled(cell: CellParams, grasp: GraspParams, location: tuple[float, float],
              perturb_key: tuple | None, arm: ArmChoiceParams | None = None) -> mujoco.MjModel:
    perturb = None
    if perturb_key is not None:
        params, seed = perturb_key
        bodies = arm_spec(arm).perturbable_bodies
        perturb = ArmPerturbation.sample(params, np.random.default_rng(seed), bodies)
    return mujoco.MjModel.from_xml_string(build_cell_mjcf(cell, grasp, location, perturb, arm))


@dataclass
class TickInfo:
    """What the world knows after a tick that the robot's sensors do not tell (ground truth);
    the water's bookkeeping is :meth:`SimCell.totals_ml`."""

    tilt_true: float = 0.0
    """The container's true tilt from upright [rad] (servo lag and arm sag included)."""
    first_outflow: bool = False


_x_state = partial(kernels.state_property, "_X")
"""A float of the tick's state vector ``SimCell._X`` (what the fused tick reads and writes)."""


_JITTER_BLOCK = 1024
"""Command delays drawn at once."""

@cache
def _fused_sense_ok() -> bool:
    """Whether the compiled sensing's encoder steps (``rint(x / step) * step``) are numpy's here,
    bit for bit (checked once per process, ties included)."""
    try:
        rng = np.random.default_rng(0x5EED)
        step = 9.6e-5
        x = np.concatenate([(np.arange(-40, 40) + 0.5) * step, rng.uniform(-4.0, 4.0, 4096)])
        got = np.empty(x.shape[0])
        kernels.kernel("rint_many")(x, step, got)
        return bool(np.array_equal(got, np.rint(x / step) * step))
    except Exception:  # noqa: BLE001 - any failure: the Python path
        return False


@cache
def _fused_tick_ok() -> bool:
    """Whether the compiled tick's arithmetic that is not plain IEEE arithmetic reproduces the
    Python path's here, bit for bit: CPython's ``math.hypot`` (its own algorithm), the C
    library's ``acos``, and numpy's 3 x 3 matrix-vector product (OpenBLAS). Checked once per
    process on random inputs."""
    try:
        rng = np.random.default_rng(0x5EED)
        n = 4096
        x = rng.uniform(-1.0, 1.0, n) * 10.0 ** rng.uniform(-8.0, 0.0, n)
        y = rng.uniform(-1.0, 1.0, n) * 10.0 ** rng.uniform(-8.0, 0.0, n)
        x[:4], y[:4] = (0.0, 1.0, 0.0, 1e-310), (0.0, 0.0, -1.0, 3e-312)
        got = np.empty(n)
        kernels.kernel("py_hypot_many")(x, y, got)
        if got.tolist() != [math.hypot(a, b) for a, b in zip(x.tolist(), y.tolist(), strict=True)]:
            return False
        c = np.concatenate([[-1.0, 1.0, 0.0], rng.uniform(-1.0, 1.0, n)])
        got = np.empty(c.shape[0])
        kernels.kernel("acos_many")(c, got)
        if got.tolist() != [math.acos(a) for a in c.tolist()]:
            return False
        R = rng.standard_normal((n, 9))
        f = rng.standard_normal((n, 3)) * 10.0 ** rng.uniform(-4.0, 1.0, (n, 1))
        got = np.empty((n, 3))
        kernels.kernel("matvec3_many")(R, f, got)
        return all(np.array_equal(got[k], R[k].reshape(3, 3) @ f[k]) for k in range(n))
    except Exception:  # noqa: BLE001 - any failure: the Python path
        return False


class SimCell:
    """One trial in the simulated cell.

    Args:
        config: the world.
        source_ml: water in the source container [ml].
        location: named receiver location or receiver (x, y) [m] in the base frame.
        grasp: named grasp or explicit grasp parameters (nominal; the trial's perturbation is
            added on top).
        seed: the trial's seed: sensor noise, offsets, drift, the grasp perturbation, the
            measured joint state's noise and the command jitter.
        perturb_grasp: draw the grasp perturbation, the fixture's and the arm repeatability's
            (off for deterministic studies).
        grasp_offset_extra_m: a further shift of the cup along the fingers [m] (e.g. Fig. 5's
            1.5 mm off-centre grasp).
        tactile: simulate the BioTacs (off: snapshots carry no tactile samples, and a pour that
            does not read them runs faster). The other sensors' draws do not depend on it.
    """

    _omega_cmd = _x_state(kernels.X_CMD, "the wrist velocity command [rad/s]")
    _omega_lagged = _x_state(kernels.X_LAGGED, "the command after the servo lag [rad/s]")
    _omega = _x_state(kernels.X_OMEGA, "the wrist velocity after the speed and acceleration limits [rad/s]")
    _omega_prev_tick = _x_state(kernels.X_PREV, "the previous tick's limited velocity [rad/s]")
    _q7_target = _x_state(kernels.X_Q7, "the wrist's position target [rad]")
    _jit_w_start = _x_state(kernels.X_JW, "where the previous tick's velocity ramp started [rad/s]")
    _jit_delay = _x_state(kernels.X_JD, "the previous tick's command delay [s]")

    def __init__(self, config: WorldConfig | None = None, source_ml: float = 220.0,
                 location: str | tuple[float, float] = "trained", grasp: str | GraspParams = "trained",
                 seed: int = 0, perturb_grasp: bool = True,
                 grasp_offset_extra_m: float = 0.0, tactile: bool = True) -> None:
        self.config = cfg = config or WorldConfig()
        self.cell = cell = cfg.cell
        self.seed = seed
        self.arm = arm_spec(cfg.arm)
        # the Gen3 keeps its historic model keys (no arm); other arms key their own models
        self._arm_key = None if cfg.arm.name == "gen3" else cfg.arm
        self._tilt_sign = self.arm.tilt_sign
        # an arm without tactile fingertips never produces BioTac samples
        self.tactile = bool(tactile) and self.arm.has_tactile
        ss = np.random.SeedSequence([int(seed), 0x9F])
        r_grasp, r_tau, r_ft, r_bt = (np.random.default_rng(s) for s in ss.spawn(4))
        self.location_xy = tuple(float(v) for v in resolve_location(cell, location))
        self.grasp_nominal = resolve_grasp(cell, grasp)
        g = self.grasp_nominal
        # the robot's measured-state and timing errors draw from streams of their own
        r_q, r_dq, r_jit = _state_streams(seed)
        rp = cfg.robot
        fixture, repeat = _grasp_draws(rp, r_grasp, _state_streams(seed, repeatability=True), perturb_grasp)
        self.grasp_fixture_error_m = fixture
        """The fixture tolerance's draw: the cup's shift along the finger and in height [m]."""
        self.grasp_repeatability_error_m = repeat
        """The arm repeatability's draw: the cup's shift in the grasp frame [m] (x across the jaws,
        y down, z along the finger); zeros when off."""
        d_off, d_h = fixture
        offset = g.offset + float(d_off) + grasp_offset_extra_m
        height = g.height + float(d_h)
        if rp.grasp_repeatability_m > 0 and perturb_grasp:
            # Across the jaws (x) the closing gripper centres the cup again. A shift down (+y) is
            # a grasp higher on the cup; on the cup's vertical wall it leaves the contact where
            # it is on the skin, so the fingertips see only the along-finger part (z).
            _, r_down, r_along = self.grasp_repeatability_error_m
            offset += r_along
            height += r_down
        self.grasp_true = dataclasses.replace(g, offset=offset, height=height)
        # a private copy: the world writes the water's mass into its model every tick
        if self._arm_key is not None:
            self.arm.check_grasp(cfg.arm, cell, self.grasp_true, "grasp (with the trial's perturbation)")
        self.model = copy.copy(_compiled(cell, self.grasp_true, self.location_xy, (cfg.truth, cfg.truth_seed),
                                         self._arm_key))
        self.nominal = _compiled(cell, self.grasp_nominal, self.location_xy, None, self._arm_key)
        m = self.model
        self.dt = cfg.robot.control_period_s
        self.nsub = int(round(self.dt / cell.arm.timestep))
        m.opt.timestep = self.dt / self.nsub
        self.data = d = mujoco.MjData(m)
        # views of the model's and the data's arrays, made once (each attribute access of a
        # MuJoCo struct builds a new numpy view: ~0.3 us, a dozen times per tick); the arrays
        # themselves never move
        self._mj_step = kernels.mj_step_address()
        self._substep_kernel = kernels.kernel("substeps") if self._mj_step is not None else None
        self._bind_views()

        # model handles
        self._liquid_body = m.body("liquid").id
        self._cup_site = m.site("cup_frame").id
        self._lip_site = m.site("lip").id
        self._grasp_site = m.site("grasp").id
        self._cup_body = m.body("cup").id
        self._tau_adr = np.array([m.sensor(f"tau_{i}").adr[0] for i in range(1, 8)], dtype=np.int64)
        a0 = int(self._tau_adr[0])
        # a slice (a view) when the seven sensors are stored side by side, as the MJCF writes them
        self._tau_idx = slice(a0, a0 + N_JOINTS) if np.array_equal(self._tau_adr, np.arange(a0, a0 + N_JOINTS)) \
            else self._tau_adr
        self._qadr = np.array([m.joint(n).qposadr[0] for n in self.arm.joint_names])
        self._vadr = np.array([m.joint(n).dofadr[0] for n in self.arm.joint_names])
        self._v7 = int(self._vadr[WRIST_JOINT])

        # the liquid and what it pours into
        self.container = _container(cfg.source_container)
        self._inner_radius = self.container.params.inner_radius_m
        if not 0.0 <= source_ml <= m3_to_ml(self.container.total_volume):
            raise ConfigError(f"source_ml = {source_ml} is out of range; the source holds 0 .. "
                              f"{m3_to_ml(self.container.total_volume):.0f} ml")
        self.liquid = Liquid(self.container, cfg.liquid, ml_to_m3(source_ml))
        rc = cell.receiver
        self.receiver = ReceiverGeometry(rc.inner_radius, self.location_xy, cell.receiver_bottom_z, rc.inner_height)
        self.receiver_capacity_ml = m3_to_ml(math.pi * rc.inner_radius**2 * rc.inner_height)

        # sensors
        self.torque_sensors = JointTorqueSensors(self.arm.torque_sensor_params(cfg.arm, cfg), r_tau)
        # the bending moments the gauges cross-talk from, computed only when they are read
        self._bending = JointBending(m, d, self.arm.joint_names) if self.torque_sensors.uses_bending else None
        self.ft = ForceTorquePlate(cfg.ft_plate, r_ft)
        self.biotac = BioTacPair(cfg.biotac, r_bt)
        dx = self.grasp_true.offset - self.grasp_nominal.offset
        self.fingertips = FingertipGrasp(cell.cup.outer_radius, offset_along_m=dx + (g.offset),
                                         params=cfg.contact)

        # the tick's state (wrist command, servo, ramp) lives in one vector the fused tick updates
        self._X = np.zeros(kernels.X_SIZE)
        # poses
        self.waypoints = waypoints(cell, self.location_xy, self.grasp_nominal, self._arm_key)
        self.q_upright = self.waypoints["pour"].copy()
        self._q7_upright = float(self.q_upright[WRIST_JOINT])
        self.t = 0.0
        self.tick_count = 0
        self._omega_cmd = 0.0
        self._omega_lagged = 0.0
        self._omega = 0.0
        self._q7_target = self.q_upright[WRIST_JOINT]
        # the held mass's centre at the last two ticks and how many are known (for its acceleration)
        self._com_hist = np.zeros(7)
        self._cup_mass = float(m.body_mass[m.body('cup').id])
        self._held_ids = np.array([self._grasp_site, self._liquid_body, self._cup_body], dtype=np.int64)
        self._loads = np.zeros(2 * kernels.LOAD_FIELDS)
        self._held_split = kernels.kernel("held_wrench_split")
        self.info = TickInfo()
        n_ms = max(1, int(round(self.dt / 1e-3)))
        self._ms = np.arange(1, n_ms + 1) * (self.dt / n_ms)
        # rows: 1 kHz sample times; columns: the physics steps of the tick (0 = the previous
        # tick's last); linear interpolation weights
        knots = np.arange(self.nsub + 1) * (self.dt / self.nsub)
        eye = np.eye(self.nsub + 1)
        self._interp_w = np.stack([np.interp(self._ms, knots, eye[j]) for j in range(self.nsub + 1)], axis=1)
        self._tau_sub = np.zeros((self.nsub + 1, N_JOINTS))
        # The wrist's servo: stiff enough to hold, damped for the wrist's own inertia. (The
        # arm-wide small-actuator gains damp the light wrist so hard that an implicit step reports
        # spikes of kv * dv that no joint torque sensor would see.)
        a7 = m.actuator("servo_7").id
        m.actuator_gainprm[a7, 0] = rp.wrist_servo_kp
        m.actuator_biasprm[a7, 1] = -rp.wrist_servo_kp
        m.actuator_biasprm[a7, 2] = -rp.wrist_servo_kv
        self._kv_over_kp = rp.wrist_servo_kv / rp.wrist_servo_kp
        self._wrist_limits = self.arm.wrist_limits(cfg.arm, rp)
        self._lag = self.arm.command_lag(cfg.arm, rp)
        self._omega_prev_tick = 0.0
        # the measured joint state (noise, encoder steps) and the command's timing jitter
        self._r_q, self._r_dq, self._r_jit = r_q, r_dq, r_jit
        self._q_noise, self._q_step = rp.joint_angle_noise_std_rad, rp.joint_angle_resolution_rad
        self._dq_noise, self._dq_step = rp.joint_velocity_noise_std_radps, rp.joint_velocity_resolution_radps
        self._measured_state = any(x > 0 for x in (self._q_noise, self._q_step, self._dq_noise, self._dq_step))
        self._jitter = rp.command_jitter_s
        self._jit_delay = 0.0  # the previous tick's command delay [s]
        self._jit_w_start = 0.0  # where the previous tick's velocity ramp started [rad/s]
        self._w_sub = np.zeros(self.nsub)
        self._profile_kernel = (kernels.kernel("substeps_profile")
                                if self._jitter > 0 and self._mj_step is not None else None)
        # the delays are drawn a block at a time (the same numbers, in the same order, as one draw a tick)
        self._jit_buf: list[float] = []
        self._jit_i = 0
        self._tick_kernel = (kernels.kernel("world_tick_packed") if self._mj_step is not None and _fused_tick_ok()
                             else None)
        self._tick_PT: np.ndarray | None = None
        self._tick_parcels = self._tick_bufs = None
        self._tick_args: tuple = ()
        lag = self._lag
        self._C = np.array([1.0 if lag <= 0 else 1.0 - math.exp(-self.dt / lag), self._tilt_sign,
                            *self._wrist_limits, self.dt, self._kv_over_kp, self._inner_radius], dtype=float)
        self._I = np.array([WRIST_JOINT, self._cup_site, self._lip_site, self._v7, self._liquid_body, self._cup_body,
                            1 if self._jitter > 0 else 0], dtype=np.int64)
        self._last_snapshot: SensorSnapshot | None = None
        self.onset_tilt_true = math.nan
        self._lip_nominal = _NominalLip(self.nominal)
        # the measured state's noise, drawn a block of ticks at a time (the same numbers, in the
        # same order, as one draw of N_JOINTS a tick)
        self._zq = self._zdq = _NO_Z
        self._z_i = _STATE_BLOCK
        self._sense_setup()

    def _bind_views(self) -> None:
        """The structs' addresses and the views of their arrays that a tick uses."""
        m, d = self.model, self.data
        self._m_addr, self._d_addr = int(m._address), int(d._address)
        self._v = _Views(d.ctrl, d.sensordata, d.qpos, d.qvel, d.site_xmat, d.site_xpos, d.xipos, d.xfrc_applied,
                         m.body_mass, m.body_ipos, m.body_inertia)

    def __deepcopy__(self, memo: dict) -> SimCell:
        """A copy that runs on its own model, data and sensor state: the addresses and views the
        compiled tick and sensing read are made again for the copy's arrays."""
        new = type(self).__new__(type(self))
        memo[id(self)] = new
        for fn in list(kernels._ready.values()):  # the compiled kernels are shared, not copied
            memo.setdefault(id(fn), fn)
        skip = {"_v", "_sense_arrays", "_PT", "_tick_arrays", "_tick_PT", "_tick_args", "_tick_parcels",
                "_tick_bufs", "_bending"}
        new.__dict__.update({k: copy.deepcopy(v, memo) for k, v in self.__dict__.items() if k not in skip})
        new._bind_views()
        new._bending = (JointBending(new.model, new.data, new.arm.joint_names) if self._bending is not None
                        else None)
        new._tick_PT = new._tick_parcels = new._tick_bufs = None
        new._tick_args = ()
        new._sense_setup()
        return new

    # -- set-up ---------------------------------------------------------------------------------

    def transfer_time(self, q_from: np.ndarray, q_to: np.ndarray) -> float:
        """Duration [s] of a joint-space waypoint move at ``transfer_speed`` (trapezoid, 1 rad/s^2)."""
        d = float(np.max(np.abs(q_to - q_from)))
        v, a = self.config.robot.transfer_speed, 1.0
        return 2 * math.sqrt(d / a) if d < v * v / a else d / v + v / a

    def go_to_pour_pose(self) -> None:
        """rest -> fixture -> grasp -> lift -> pour pose (kinematic), then settle dynamically."""
        seq = ["rest", "fixture_approach", "grasp", "lift", "pour"]
        q = self.waypoints["rest"].copy()
        for name in seq[1:]:
            q_next = self.waypoints[name]
            self.t += self.transfer_time(q, q_next)
            q = q_next
        d, m = self.data, self.model
        d.qpos[self._qadr] = self.q_upright
        d.qvel[:] = 0.0
        d.ctrl[:N_JOINTS] = self.q_upright
        self._set_liquid_load(self.liquid_step_static())
        # The arm's own controller compensates gravity with its model: the nominal arm and the
        # nominal empty cup (it does not know the water), computed at the pour pose.
        self._set_feedforward()
        self.data.time = self.t
        mujoco.mj_forward(m, d)
        self._tau_sub[:] = d.sensordata[self._tau_adr]
        n_settle = int(round(self.config.robot.settle_s / self.dt))
        for _ in range(n_settle):
            self._physics_tick()
            self._sense(discard=True)

    def _set_feedforward(self) -> None:
        nm = self.nominal
        nd = mujoco.MjData(nm)
        nd.qpos[self._qadr] = self.q_upright
        mujoco.mj_forward(nm, nd)
        ff = nd.qfrc_bias[self._vadr].copy()
        self.data.ctrl[N_JOINTS:2 * N_JOINTS] = ff

    def liquid_step_static(self):
        """Liquid state with the cup upright, before anything moves (for the initial load)."""
        return self.liquid.snapshot(self.dt)

    # -- the tick -------------------------------------------------------------------------------

    def command_wrist_velocity(self, omega: float) -> None:
        """Wrist tilt velocity command [rad/s] (positive tilts toward the receiver)."""
        if not math.isfinite(omega):
            omega = 0.0
        self._omega_cmd = float(omega)

    def _physics_tick(self) -> None:
        jit = self._jitter > 0
        if self._tick_kernel is not None and (self._profile_kernel if jit else self._substep_kernel) is not None:
            self._fused_tick(jit)
            return
        dt = self.dt
        # servo lag: the command reaches the joint through a first-order lag ...
        lag = self._lag
        a = 1.0 if lag <= 0 else 1.0 - math.exp(-dt / lag)
        self._omega_lagged += a * (self._tilt_sign * self._omega_cmd - self._omega_lagged)
        # ... then the speed and acceleration limits of the wrist actuator
        vmax, amax = self._wrist_limits
        w = min(max(self._omega_lagged, -vmax), vmax)
        dw = amax * dt
        w = min(max(w, self._omega - dw), self._omega + dw)
        self._omega = w
        v = self._v
        # The wrist's position target moves every physics step (as the arm's 1 kHz joint loop
        # interpolates a velocity command); a target that jumped once per tick would make the
        # servo torque a sawtooth that the torque samples alias. The velocity feed-forward
        # cancels the servo damping's steady lag.
        # The velocity itself ramps across the tick, so the acceleration limit holds inside it.
        n = self.nsub
        w0 = self._omega_prev_tick
        self._omega_prev_tick = w
        sub = self._tau_sub
        sub[0] = sub[-1]
        if jit:
            delay = self._next_delay()
            jittered_ramp(self._w_sub, self._jit_w_start, w0, w, self._jit_delay, delay, dt)
            self._jit_w_start, self._jit_delay = w0, delay
            q7 = self._step_physics(w0, (w - w0) / n, dt / n, self._q7_target, self._w_sub)
        else:
            q7 = self._step_physics(w0, (w - w0) / n, dt / n, self._q7_target)
        self._q7_target = q7
        self.t += dt
        self.tick_count += 1
        # liquid: tilt from the container axis, lip from the true kinematics
        xm = v.site_xmat[self._cup_site].tolist()
        zc = (xm[2], xm[5], xm[8])
        cos_t = max(-1.0, min(1.0, zc[2]))
        theta = math.acos(cos_t)
        # the pour direction is horizontal, perpendicular to the tilt axis (container y), toward
        # the lip: y_c x z_world. (The lip's own horizontal direction reverses beyond 90 deg.)
        px, py = xm[4], -xm[1]
        nx = math.hypot(px, py) or 1.0
        pour_dir = (px / nx, py / nx, 0.0)
        dq7 = float(v.qvel[self._v7])
        lip = v.site_xpos[self._lip_site]
        step = self.liquid.step(dt, theta, self._tilt_sign * dq7, lip, pour_dir, self.receiver)
        self._set_liquid_load(step)
        self._last_liquid = step
        self._last_load, self._last_lxy, self._last_load_dt = step.receiver_load_n, step.landing_xy_w, step.load_dt_s
        info = self.info
        info.tilt_true = theta
        if step.first_outflow and not info.first_outflow:
            info.first_outflow = True
            self.onset_tilt_true = theta

    def _next_delay(self) -> float:
        """This tick's command delay [s], from the block drawn ahead."""
        i = self._jit_i
        buf = self._jit_buf
        if i >= len(buf):
            buf = self._jit_buf = self._r_jit.uniform(0.0, self._jitter, _JITTER_BLOCK).tolist()
            i = 0
        self._jit_i = i + 1
        return buf[i]

    def _fused_tick(self, jit: bool) -> None:
        """:meth:`_physics_tick` through the compiled :func:`pourfeel.sim.kernels.world_tick`: the
        servo, the physics steps, the liquid and its load on the cup in one call."""
        dt = self.dt
        lq = self.liquid
        n, bufs, received0 = lq._begin(dt, self.receiver)
        P = lq._P
        if P is not self._tick_parcels or bufs is not self._tick_bufs:
            self._tick_args = self._fused_args(P, bufs)
            self._tick_parcels, self._tick_bufs = P, bufs
        X = self._X
        if jit:
            X[kernels.X_DELAY] = self._next_delay()
        self._tick_kernel(*self._tick_args)
        self.t += dt
        self.tick_count += 1
        # what the sensing reads of the step (the full LiquidStep is not built here)
        self._last_liquid = None
        self._last_load, self._last_lxy, self._last_load_dt, first = lq._finish_load(dt, n, bufs, received0)
        info = self.info
        theta = float(X[kernels.X_THETA])
        info.tilt_true = theta
        if first and not info.first_outflow:
            info.first_outflow = True
            self.onset_tilt_true = theta

    def _fused_args(self, P: np.ndarray, bufs: tuple) -> tuple:
        """The compiled tick's arguments: the table of its fixed arrays (made once and never
        replaced: the cell keeps them), the parcels and the load buffers."""
        if self._tick_PT is None:
            v, m, lq = self._v, self.model, self.liquid
            V, D, ret, weir, ext, CT = lq._tables
            arrays = [self._X, self._C, self._I, v.ctrl, v.sensordata, self._tau_adr, self._tau_sub, self._w_sub,
                      v.qvel, v.site_xmat, v.site_xpos, m.body_mass, m.body_ipos, m.body_inertia, v.xfrc_applied,
                      lq._S, lq._K, lq._zh, V, D, ret, weir, ext, CT, lq._scratch, lq._O]
            assert len(arrays) == kernels.T_ARRAYS
            self._tick_arrays = arrays  # the addresses in the table stay valid while the cell holds them
            self._tick_PT = kernels.address_table(arrays, (self._mj_step, self._m_addr, self._d_addr))
        return (self._tick_PT, P, *bufs)

    def _step_physics(self, w0: float, dw: float, h: float, q7: float, w_sub: np.ndarray | None = None) -> float:
        """The tick's physics steps from wrist target ``q7``: the velocity ramps by ``dw`` per
        step of ``h`` seconds from ``w0`` (or takes the values ``w_sub``, one per step, where the
        command's timing jitter shaped them); the torque sensors' values after each step go to
        ``_tau_sub[1:]``. Returns the wrist target after the tick."""
        v, kvkp = self._v, self._kv_over_kp
        if w_sub is not None:
            kern = self._profile_kernel
            if kern is not None:
                return kern(self._mj_step, self._m_addr, self._d_addr, v.ctrl, v.sensordata, self._tau_adr,
                            self._tau_sub, WRIST_JOINT, w_sub, h, q7, kvkp)
            m, d, sub, tadr, ctrl, sens = self.model, self.data, self._tau_sub, self._tau_idx, v.ctrl, v.sensordata
            for k in range(1, self.nsub + 1):
                wk = float(w_sub[k - 1])
                q7 += wk * h
                ctrl[WRIST_JOINT] = q7 + kvkp * wk
                mujoco.mj_step(m, d)
                sub[k] = sens[tadr]
            return q7
        kern = self._substep_kernel
        if kern is not None:  # the loop compiled, calling MuJoCo's C mj_step directly
            return kern(self._mj_step, self._m_addr, self._d_addr, v.ctrl, v.sensordata, self._tau_adr, self._tau_sub,
                        WRIST_JOINT, w0, dw, h, q7, kvkp)
        m, d, sub, tadr, ctrl, sens = self.model, self.data, self._tau_sub, self._tau_idx, v.ctrl, v.sensordata
        mj_step = mujoco.mj_step
        for k in range(1, self.nsub + 1):
            wk = w0 + dw * k
            q7 += wk * h
            ctrl[WRIST_JOINT] = q7 + kvkp * wk
            mj_step(m, d)
            sub[k] = sens[tadr]
        return q7

    def _set_liquid_load(self, step) -> None:
        v = self._v
        b = self._liquid_body
        mass = max(step.source_mass_kg, 1e-6)
        v.body_mass[b] = mass
        v.body_ipos[b] = step.source_com_c
        # Rotational inertia of the water matters little for the joint torques (the wrist turns
        # slowly); a thin-disc estimate keeps it positive and cheap.
        r = self._inner_radius
        i = 0.25 * mass * r * r
        v.body_inertia[b] = (i, i, 2 * i)
        # Forces the rigid-body water does not carry (slosh reaction, jet): applied at the cup.
        R = v.site_xmat[self._cup_site].reshape(3, 3)
        v.xfrc_applied[self._cup_body, :3] = R @ step.source_force_c

    def _sense_setup(self) -> None:
        """The fused sensing's constants: the addresses and shapes of the arrays it reads (made
        once here and never replaced: the cell keeps them), its flags and scalars."""
        self._sense_kernel = None
        self._n_ms = self._ms.shape[0]
        self._ms0, self._msl = float(self._ms[0]), float(self._ms[-1])
        rne = kernels.mj_function_address("mj_rnePostConstraint")
        if self._mj_step is None or rne is None or not _fused_sense_ok():
            return
        m, d, ts, ft, bt = self.model, self.data, self.torque_sensors, self.ft, self.biotac
        b = self._bending
        i8 = np.int64
        none2, none_i = np.zeros((1, 1)), np.zeros(1, dtype=i8)
        bend_arrays = ((d.cfrc_int, d.subtree_com, d.xanchor, d.xmat, b._jid, b._body, b._root, b._perp, b._out)
                       if b is not None else (none2, none2, none2, none2, none_i, none_i, none_i,
                                              np.zeros((1, 1, 1)), ts._no_bend))
        rp = self.config.robot
        NS = np.zeros(kernels.NS_SIZE)
        NS[kernels.NS_QNOISE], NS[kernels.NS_QSTEP] = rp.joint_angle_noise_std_rad, rp.joint_angle_resolution_rad
        NS[kernels.NS_DQNOISE], NS[kernels.NS_DQSTEP] = (rp.joint_velocity_noise_std_radps,
                                                         rp.joint_velocity_resolution_radps)
        NS[kernels.NS_MCUP], NS[kernels.NS_DT], NS[kernels.NS_G] = self._cup_mass, self.dt, GRAVITY
        NS[kernels.NS_LOCX], NS[kernels.NS_LOCY] = self.location_xy
        arrays = [d.qpos, d.qvel, np.ascontiguousarray(self._qadr, dtype=i8), np.ascontiguousarray(self._vadr, dtype=i8),
                  *bend_arrays, self._ms, self._interp_w, self._tau_sub, ts._P, ts._kr, ts._E, ts._Z, ft._state,
                  ft._scratch, ft._last, ft._oxy, d.site_xmat, d.site_xpos, d.xipos, d.xfrc_applied, m.body_mass,
                  self._held_ids, self._com_hist, self.fingertips.constants, self._loads, bt._gk, _biotac._Q, bt._K,
                  bt._u, bt._slow, bt._creep_state, NS]
        assert len(arrays) == kernels.W_ARRAYS
        try:
            PT = kernels.address_table(arrays, (0,) * kernels.F_SIZE)
        except ValueError:  # an array of another layout: the Python path
            return
        fl = 4 * kernels.W_ARRAYS
        PT[fl + kernels.F_BEND] = b is not None
        PT[fl + kernels.F_TFLAGS] = ts._flags
        PT[fl + kernels.F_TACTILE] = self.tactile
        PT[fl + kernels.F_QNOISE], PT[fl + kernels.F_QSTEP] = self._q_noise > 0, self._q_step > 0
        PT[fl + kernels.F_DQNOISE], PT[fl + kernels.F_DQSTEP] = self._dq_noise > 0, self._dq_step > 0
        self._sense_arrays = arrays  # the addresses in PT stay valid while the cell holds them
        self._PT = PT
        self._rne = rne
        self._sense_kernel = kernels.kernel("world_sense")

    def _sense(self, discard: bool = False) -> SensorSnapshot | None:
        """The tick's sensor samples (``discard``: advance the sensors, return None). A plate whose
        ``measure`` is replaced on the instance (a :class:`~pourfeel.sim.sensors.PlateRecorder`)
        is read through it: the Python path."""
        if self._sense_kernel is None or self._last_load.shape[0] != self._n_ms or "measure" in self.ft.__dict__:
            return self._sense_py(discard)
        return self._sense_fused(discard)

    def _sense_fused(self, discard: bool) -> SensorSnapshot | None:
        """:meth:`_sense` through the compiled :func:`pourfeel.sim.kernels.world_sense`."""
        load = self._last_load
        t = self.t
        t0 = t - self.dt
        n = self._n_ms
        # the torque sensors' drift knot and noise rows (JointTorqueSensors.measure_interpolated)
        ts = self.torque_sensors
        tm = 0.5 * ((t0 + self._ms0) + (t0 + self._msl))
        x = tm * _sensors._INV_KNOT
        i = int(x)
        if i != ts._knot or not tm >= 0.0:
            i, _ = ts._locate(tm)
            ts._knot = i
        noise = ts._noise
        if noise is None:
            nbuf, npos = ts._no_noise(n), 0
        else:
            npos = noise._pos
            nbuf = noise._buf
            if npos + n <= nbuf.shape[0]:
                noise._pos = npos + n
            else:
                nbuf, npos = noise.take(n), 0
        # the plate's block and output rows (ForceTorquePlate.measure)
        ft = self.ft
        blk = ft._block(n)
        ft._k += n
        rs, m = ft._rows, blk.m
        rpos = rs._pos
        rbuf = rs._buf
        if rpos + m <= rbuf.shape[0]:
            rs._pos = rpos + m
        else:
            rbuf, rpos = rs.take(m), 0
        # the electrodes' row and drift (BioTacPair.sample_vector)
        if self.tactile:
            bt = self.biotac
            if abs(t - bt._drift_t) > _biotac._DRIFT_UPDATE_S:
                bt._drift_now = bt.drift_rate * t
                bt._drift_t = t
            rows = bt._rows
            bpos = rows._pos
            bbuf = rows._buf
            if bpos < bbuf.shape[0]:
                rows._pos = bpos + 1
            else:
                bbuf, bpos = rows.take(1), 0
            drift = bt._drift_now
            btv = np.empty((1, N_FINGERS, N_ELECTRODES), dtype=np.int16)
            bt_t = np.array([t])
        else:
            bbuf, bpos, drift, btv, bt_t = _NO_BT_ROWS, 0, _NO_DRIFT, _NO_BIOTAC_OUT, _NO_T
        measure = self._measured_state and not discard
        zpos = self._state_noise_row() if measure else 0
        tau_t = np.empty(n)
        tau = np.empty((n, N_JOINTS))
        ftv = np.empty((m, 6))
        ft_t = np.empty(m)
        q = np.empty(N_JOINTS)
        dq = np.empty(N_JOINTS)
        self._sense_kernel(self._rne, self._m_addr, self._d_addr, self._PT, t0, t, i, x - i, ts._knots, nbuf, npos,
                           blk.G, blk.idx, load, self._last_lxy, rbuf, rpos, bbuf, bpos, drift, self._zq, self._zdq,
                           zpos, measure, tau_t, tau, ftv, ft_t, btv, q, dq)
        if m:
            ft._has_output = True
        if discard:
            return None
        if not self.tactile:
            btv = _NO_BIOTAC
        tilt = self._tilt_sign * (float(q[WRIST_JOINT]) - self._q7_upright)
        snap = SensorSnapshot(t=t, q=q, dq=dq, tau=tau, tau_t=tau_t, ft=ftv, ft_t=ft_t,
                              biotac=btv, biotac_t=bt_t, tilt=tilt)
        self._last_snapshot = snap
        return snap

    def _state_noise_row(self) -> int:
        """This tick's row of the measured state's noise (``_zq``, ``_zdq``), drawn a block of
        ticks ahead (rows: ticks; angles and velocities from their own streams, each drawn only
        where its noise is on)."""
        i = self._z_i
        if i >= _STATE_BLOCK:
            if self._q_noise > 0:
                self._zq = kernels.standard_normal(self._r_q, (_STATE_BLOCK, N_JOINTS))
            if self._dq_noise > 0:
                self._zdq = kernels.standard_normal(self._r_dq, (_STATE_BLOCK, N_JOINTS))
            i = 0
        self._z_i = i + 1
        return i

    def _sense_py(self, discard: bool = False) -> SensorSnapshot | None:
        """The sensing in Python and the sensors' own methods (where the fused kernel is not used)."""
        v = self._v
        t0 = self.t - self.dt
        # 1 kHz true torques, linearly interpolated between the physics steps' values (2 ms
        # apart by default); each 1 ms sample then gets its own sensor error and noise.
        tau_t = t0 + self._ms
        q = v.qpos[self._qadr]
        dq = v.qvel[self._vadr]
        bend = self._bending() if self._bending is not None else None
        tau = self.torque_sensors.measure_interpolated(tau_t, self._interp_w, self._tau_sub, q, dq, bend)
        load = self._last_load
        n = load.shape[0]
        ft_in_t = tau_t if n == self._ms.shape[0] else t0 + np.arange(1, n + 1) * self._last_load_dt
        lxy = self._last_lxy
        if math.isnan(lxy[0]):
            off = (0.0, 0.0)
        else:
            off = (float(lxy[0] - self.location_xy[0]), float(lxy[1] - self.location_xy[1]))
        ft_t, ft = self.ft.measure(ft_in_t, load, off)
        if self.tactile:
            bt = self.biotac.sample_vector(self.t, self._fingertip_loads())[None]
            bt_t = np.array([self.t])
        else:
            bt, bt_t = _NO_BIOTAC, _NO_T
        if discard:
            return None
        if self._measured_state:  # the robot reports measured angles; the physics keeps the true ones
            q, dq = self._measure_state(q, dq)
        tilt = self._tilt_sign * (float(q[WRIST_JOINT]) - self._q7_upright)
        snap = SensorSnapshot(t=self.t, q=q, dq=dq, tau=tau, tau_t=tau_t, ft=ft, ft_t=ft_t,
                              biotac=bt, biotac_t=bt_t, tilt=tilt)
        self._last_snapshot = snap
        return snap

    def _measure_state(self, q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The joint angles [rad] and velocities [rad/s] the robot reports for the true ``q``,
        ``dq``: white noise, then the encoder's (and the velocity estimate's) step."""
        # (q and dq are the tick's own copies of the physics' arrays: fancy-indexed)
        i = self._state_noise_row()
        if self._q_noise > 0:
            q = q + self._zq[i] * self._q_noise
        if self._q_step > 0:
            q = np.rint(q / self._q_step) * self._q_step
        if self._dq_noise > 0:
            dq = dq + self._zdq[i] * self._dq_noise
        if self._dq_step > 0:
            dq = np.rint(dq / self._dq_step) * self._dq_step
        return q, dq

    def _fingertip_loads(self) -> np.ndarray:
        """Wrench the gripper applies to cup + water, in the grasp frame (quasi-static + slosh),
        split over the fingertips: the loads vector of :func:`pourfeel.sim.kernels.grasp_split`
        (``biotac.loads_from_vector`` makes it a :class:`~pourfeel.sim.biotac.FingertipLoads`)."""
        v = self._v
        self._held_split(v.site_xmat, v.site_xpos, v.xipos, v.xfrc_applied, v.body_mass, self._held_ids,
                         self._cup_mass, self.dt, GRAVITY, self._com_hist, self.fingertips.constants, self._loads)
        return self._loads

    def tick(self) -> SensorSnapshot:
        """Advance one control period and return the sensor samples it produced."""
        self._physics_tick()
        snap = self._sense()
        assert snap is not None
        return snap

    # -- after the pour -------------------------------------------------------------------------

    def settle_liquid(self, max_s: float = 10.0) -> None:
        """Upright and still: let the tail drain and every parcel in flight land (for weighing)."""
        n = int(max_s / self.dt)
        for _ in range(n):
            if self.liquid.in_flight_volume <= 0.0 and self.liquid.head < 0.0:
                break
            self._physics_tick()

    def return_to_fixture(self) -> None:
        """Pour pose -> back -> grasp (place) -> fixture approach -> rest, kinematically."""
        q = self.data.qpos[self._qadr].copy()
        for name in ("back", "grasp", "fixture_approach"):
            self.t += self.transfer_time(q, self.waypoints[name])
            q = self.waypoints[name]
        self.t += self.transfer_time(q, self.waypoints["rest"])

    def totals_ml(self) -> dict[str, float]:
        """Where the water is [ml]: source, in flight, received, spilled."""
        lq = self.liquid
        return {"source_ml": m3_to_ml(lq.source_volume), "in_flight_ml": m3_to_ml(lq.in_flight_volume),
                "received_ml": m3_to_ml(lq.received_volume), "spilled_ml": m3_to_ml(lq.spilled_volume)}

    def poured_n_true(self, initial_ml: float) -> float:
        """True weight that has left the source [N]."""
        return (ml_to_m3(initial_ml) - self.liquid.source_volume) * WATER_DENSITY * GRAVITY

    def lip_height_above_receiver(self, q: np.ndarray, received_n: float) -> float:
        """Nominal lip height above the receiver's liquid surface [m]: lip from the nominal
        kinematics at ``q``, surface from the receiver's geometry and the weight it has
        received [N] (the paper's ground-truth geometry)."""
        r = self.cell.receiver
        depth = max(received_n, 0.0) / (WATER_DENSITY * GRAVITY) / (math.pi * r.inner_radius**2)
        return max(self._lip_nominal.height(q) - (self.cell.receiver_bottom_z + depth), 0.0)

    @property
    def tilt(self) -> float:
        """Wrist tilt from upright [rad] (commanded frame)."""
        return self._tilt_sign * (self.data.qpos[self._qadr[WRIST_JOINT]] - self.q_upright[WRIST_JOINT])


_STATE_TAG = 0x5354
"""Keeps the streams of the measured state, the command jitter and the arm's repeatability apart
from the trial's other streams."""

RP_PER_SIGMA = 2.0 * math.sqrt(2.0 / math.pi) + 3.0 * math.sqrt(3.0 - 8.0 / math.pi)
"""ISO 9283 repeatability RP (mean + 3 std of the distance from the mean position) of an isotropic
3-D Gaussian position error, in units of its per-axis std (the distance is Maxwell distributed:
mean 2 sqrt(2/pi), std sqrt(3 - 8/pi)): 3.616."""


def _state_streams(seed: int, repeatability: bool = False):
    """The trial's streams of the measured joint angles, velocities and the command jitter (or,
    ``repeatability``, that of the arm's repeatability): children of a seed sequence of their own,
    so the trial's four other streams (grasp fixture, torque, F/T, BioTac) draw as before."""
    kids = np.random.SeedSequence([int(seed), 0x9F, _STATE_TAG]).spawn(4)
    if repeatability:
        return np.random.default_rng(kids[3])
    return tuple(np.random.default_rng(k) for k in kids[:3])


def _grasp_draws(rp: RobotParams, r_fixture: np.random.Generator, r_repeat: np.random.Generator,
                 perturb: bool) -> tuple[tuple[float, float], tuple[float, float, float]]:
    e = rp.grasp_perturbation_m if perturb else 0.0
    d_off, d_h = (r_fixture.uniform(-e, e, 2) if e > 0 else (0.0, 0.0))
    rep = rp.grasp_repeatability_m if perturb else 0.0
    r = r_repeat.standard_normal(3) * (rep / RP_PER_SIGMA) if rep > 0 else (0.0, 0.0, 0.0)
    return (float(d_off), float(d_h)), (float(r[0]), float(r[1]), float(r[2]))


def trial_grasp_errors(robot: RobotParams, seed: int, perturb_grasp: bool = True
                       ) -> tuple[tuple[float, float], tuple[float, float, float]]:
    """The grasp errors :class:`SimCell` draws for trial ``seed``: the fixture tolerance's (the
    cup's shift along the finger and in height [m], uniform within +-``grasp_perturbation_m``)
    and the arm repeatability's (the cup's shift in the grasp frame [m]: x across the jaws, y
    down, z along the finger; isotropic Gaussian, per-axis std ``grasp_repeatability_m`` /
    :data:`RP_PER_SIGMA`), from independent streams."""
    r_fixture = np.random.default_rng(np.random.SeedSequence([int(seed), 0x9F]).spawn(1)[0])
    return _grasp_draws(robot, r_fixture, _state_streams(seed, repeatability=True), perturb_grasp)


def jittered_ramp(out: np.ndarray, w_prev: float, w0: float, w1: float, delay_prev: float, delay: float,
                  dt: float) -> np.ndarray:
    """Wrist velocity [rad/s] at the end of each of the ``len(out)`` physics steps of a tick of
    ``dt`` seconds, when each tick's command reaches the servo late.

    Without jitter the velocity ramps from ``w0`` (the previous tick's command) to ``w1`` over
    the tick. Here each tick's ramp is shifted by its own delay: until ``delay`` [s] into this
    tick the previous ramp (``w_prev`` -> ``w0``, shifted by ``delay_prev``) still acts, and from
    then this tick's ramp (``w0`` -> ``w1`` over ``dt``) runs, finishing in the next tick. Both
    delays lie in [0, dt). Writes and returns ``out``.
    """
    n = out.shape[0]
    h = dt / n
    for k in range(n):
        t = (k + 1) * h
        if t < delay:
            out[k] = w_prev + (w0 - w_prev) * min(1.0, (t + dt - delay_prev) / dt)
        else:
            out[k] = w0 + (w1 - w0) * min(1.0, (t - delay) / dt)
    return out


class _Views(NamedTuple):
    """The MuJoCo arrays a tick reads and writes (views made once)."""

    ctrl: np.ndarray
    sensordata: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    site_xmat: np.ndarray
    site_xpos: np.ndarray
    xipos: np.ndarray
    xfrc_applied: np.ndarray
    body_mass: np.ndarray
    body_ipos: np.ndarray
    body_inertia: np.ndarray


_NO_BIOTAC = np.zeros((0, N_FINGERS, N_ELECTRODES))
_NO_T = np.zeros(0)
_NO_BT_ROWS = np.zeros((1, N_FINGERS, N_ELECTRODES))
_NO_DRIFT = np.zeros((N_FINGERS, N_ELECTRODES))
_NO_BIOTAC_OUT = np.zeros((1, N_FINGERS, N_ELECTRODES), dtype=np.int16)
_NO_Z = np.zeros((1, N_JOINTS))
_STATE_BLOCK = 512
"""Ticks of the measured state's noise drawn at once."""


class _NominalLip:
    """Lip position from the nominal model's kinematics (what the estimator side can compute)."""

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self.data = mujoco.MjData(model)
        self._qadr = np.array([model.joint(n).qposadr[0] for n in joint_names_in(model)])
        self._site = model.site("lip").id

    def height(self, q: np.ndarray) -> float:
        """Lip height [m] in the base frame at joint angles ``q`` (7,)."""
        self.data.qpos[self._qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        return float(self.data.site_xpos[self._site, 2])


@lru_cache(maxsize=8)
def _container(params: ContainerParams) -> Container:
    return Container(params)


class SimRobot:
    """The :class:`~pourfeel.robot.base.Robot` protocol over a :class:`SimCell`."""

    def __init__(self, cell: SimCell):
        self.cell = cell
        self.control_period = cell.dt
        self._snap: SensorSnapshot | None = None

    def now(self) -> float:
        return self.cell.t

    def read(self) -> SensorSnapshot:
        if self._snap is None:
            self._snap = self.cell.tick()
        snap, self._snap = self._snap, None
        return snap

    def command_wrist_velocity(self, omega: float) -> None:
        self.cell.command_wrist_velocity(omega)

    def tick(self) -> None:
        self._snap = self.cell.tick()


__all__ = ["N_ELECTRODES", "N_FINGERS", "RP_PER_SIGMA", "RobotParams", "SimCell", "SimRobot", "WorldConfig",
           "jittered_ramp", "load_world", "trial_grasp_errors"]
