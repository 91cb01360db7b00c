"""The vehicle: an MJCF quadrotor stepped with MJX.

Control input: four per-rotor thrusts in newtons (``ctrl_4``), rotors in X layout numbered
front-right, front-left, rear-left, rear-right. MuJoCo clips them to ``[0, thrust_max]`` (ctrlrange) and
passes them through a first-order motor lag (``filterexact`` actuator dynamics, time constant
``motor_tau``), so the applied thrust is the actuator state ``act``. Each rotor is a site actuator with
force along body z and a reaction yaw torque ``spin * yaw_coef * thrust``. Linear drag is free-joint
damping on the translational dofs (``-drag_lin * v``, world frame) and ``-drag_ang * omega`` on the
rotational ones. Contacts and constraints are disabled: obstacles are data (envs.forest), checked
analytically.

Shape legend: ``x3`` vector, ``x4`` quaternion (w, x, y, z) or the four rotors, ``4x4`` allocation matrix;
``wrench_x4`` is (collective thrust N, torque x, torque y, torque z N m) in the body frame.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

_HI = jax.lax.Precision.HIGHEST  # true float32 dots: a GPU's default rounds them to TF32 (fpjax.bernstein)

GRAVITY = 9.81
# Rotor sign pattern of the X layout: position signs (x, y) and spin direction (+1 reacts +z torque).
_ROTOR_XY_SIGN = np.array([[1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0]])
_ROTOR_SPIN = np.array([1.0, -1.0, 1.0, -1.0])


@dataclasses.dataclass(frozen=True)
class QuadConfig:
    """Vehicle parameters: a 3.5-inch frame with a Jetson Orin NX and a RealSense D455."""

    mass: float = 1.3  # kg, all-up
    inertia: tuple[float, float, float] = (0.0045, 0.0050, 0.0080)  # kg m^2, body principal axes
    arm: float = 0.08  # m, centre to rotor axis (160 mm motor-to-motor diagonal)
    thrust_max: float = 10.0  # N per rotor: thrust/weight 3.14 at 1.3 kg
    yaw_coef: float = 0.016  # m, rotor reaction torque per newton of thrust
    motor_tau: float = 0.02  # s, first-order motor time constant
    drag_lin: float = 0.25  # N s/m, isotropic linear drag
    drag_ang: float = 0.002  # N m s/rad, rotational damping
    dt: float = 0.002  # s, physics step (500 Hz)

    def __post_init__(self):
        checks = {
            "mass": self.mass > 0,
            "arm": self.arm > 0,
            "yaw_coef": self.yaw_coef > 0,
            "motor_tau": self.motor_tau > 0,
            "drag_lin": self.drag_lin >= 0,
            "drag_ang": self.drag_ang >= 0,
            "dt": self.dt > 0,
            "inertia": len(self.inertia) == 3 and min(self.inertia) > 0,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"QuadConfig.{name}={getattr(self, name)!r} is out of range")
        if self.thrust_to_weight < 1.0:
            raise ValueError(
                f"QuadConfig.thrust_max={self.thrust_max!r} gives thrust/weight "
                f"{self.thrust_to_weight:.2f} < 1: the vehicle cannot hover"
            )

    @property
    def thrust_to_weight(self) -> float:
        return 4 * self.thrust_max / (self.mass * GRAVITY)

    @property
    def hover_thrust(self) -> float:
        """Per-rotor thrust that balances gravity, N."""
        return self.mass * GRAVITY / 4


class QuadState(NamedTuple):
    """Kinematic state read from mjx.Data."""

    pos_x3: jnp.ndarray  # world position, m
    quat_x4: jnp.ndarray  # body to world, wxyz
    vel_x3: jnp.ndarray  # world linear velocity, m/s
    omega_x3: jnp.ndarray  # body angular velocity, rad/s
    thrust_x4: jnp.ndarray  # applied rotor thrusts (motor states), N


def rotor_positions(cfg: QuadConfig) -> np.ndarray:
    """Rotor centres in the body frame, 4x3."""
    a = cfg.arm / np.sqrt(2.0)
    return np.concatenate([a * _ROTOR_XY_SIGN, np.zeros((4, 1))], axis=1)


def allocation(cfg: QuadConfig) -> np.ndarray:
    """Matrix A (4x4) with wrench_x4 = A @ thrust_x4 (moments about the centre of mass)."""
    r = rotor_positions(cfg)
    return np.stack([np.ones(4), r[:, 1], -r[:, 0], _ROTOR_SPIN * cfg.yaw_coef])


def mix(wrench_x4, cfg: QuadConfig):
    """Rotor thrusts realising a body wrench, clipped to [0, thrust_max] (batched over leading dims)."""
    a_inv = jnp.asarray(np.linalg.inv(allocation(cfg)), jnp.float32)
    thrust_x4 = jnp.einsum("ij,...j->...i", a_inv, wrench_x4, precision=_HI)
    return jnp.clip(thrust_x4, 0.0, cfg.thrust_max)


def mjcf(cfg: QuadConfig) -> str:
    """MJCF text of the vehicle alone (no ground: contacts are disabled)."""
    ixx, iyy, izz = cfg.inertia
    sites, actuators = [], []
    for i, (x, y, _) in enumerate(rotor_positions(cfg)):
        sites.append(f'<site name="rotor{i}" pos="{x:.6f} {y:.6f} 0.02" size="0.02"/>')
        actuators.append(
            f'<general name="rotor{i}" site="rotor{i}" dyntype="filterexact" '
            f'dynprm="{cfg.motor_tau}" gear="0 0 1 0 0 {_ROTOR_SPIN[i] * cfg.yaw_coef:.6f}" '
            f'ctrlrange="0 {cfg.thrust_max}" ctrllimited="true"/>'
        )
    nl = "\n      "
    return f"""<mujoco model="quadrotor">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.dt}" gravity="0 0 {-GRAVITY}" integrator="Euler">
    <flag contact="disable" constraint="disable"/>
  </option>
  <worldbody>
    <body name="quad" pos="0 0 1">
      <joint name="root" type="free" damping="{cfg.drag_lin}"/>
      <inertial pos="0 0 0" mass="{cfg.mass}" diaginertia="{ixx} {iyy} {izz}"/>
      <geom type="box" size="0.07 0.05 0.025" rgba="0.2 0.2 0.2 1"/>
      {nl.join(sites)}
    </body>
  </worldbody>
  <actuator>
    {(nl[:-2]).join(actuators)}
  </actuator>
</mujoco>
"""


def build_model(cfg: QuadConfig) -> mujoco.MjModel:
    """Compiled MjModel with per-dof drag (MJCF damping is per joint, so rotational dofs are set here)."""
    model = mujoco.MjModel.from_xml_string(mjcf(cfg))
    model.dof_damping[:] = [cfg.drag_lin] * 3 + [cfg.drag_ang] * 3
    return model


def put_model(cfg: QuadConfig) -> mjx.Model:
    return mjx.put_model(build_model(cfg))


def init_data(mx: mjx.Model, pos_x3, quat_x4=None, vel_x3=None, omega_x3=None, thrust_x4=None):
    """mjx.Data at the given state; motors default to hover thrust so the vehicle starts in trim."""
    d = mjx.make_data(mx)
    pos_x3 = jnp.asarray(pos_x3, jnp.float32)
    quat_x4 = jnp.array([1.0, 0, 0, 0]) if quat_x4 is None else jnp.asarray(quat_x4)
    zero3 = jnp.zeros(3)
    vel_x3 = zero3 if vel_x3 is None else jnp.asarray(vel_x3)
    omega_x3 = zero3 if omega_x3 is None else jnp.asarray(omega_x3)
    if thrust_x4 is None:
        hover = -mx.opt.gravity[2] * mx.body_mass[1] / 4
        thrust_x4 = jnp.full(4, hover)
    return d.replace(
        qpos=jnp.concatenate([pos_x3, quat_x4]).astype(d.qpos.dtype),
        qvel=jnp.concatenate([vel_x3, omega_x3]).astype(d.qvel.dtype),
        act=jnp.asarray(thrust_x4, d.act.dtype),
        ctrl=jnp.asarray(thrust_x4, d.ctrl.dtype),
    )


def read_state(d: mjx.Data) -> QuadState:
    return QuadState(d.qpos[0:3], d.qpos[3:7], d.qvel[0:3], d.qvel[3:6], d.act)


def step(mx: mjx.Model, d: mjx.Data, thrust_x4) -> mjx.Data:
    """One physics step with rotor thrust commands (clipped by MuJoCo's ctrlrange)."""
    return mjx.step(mx, d.replace(ctrl=jnp.asarray(thrust_x4, d.ctrl.dtype)))
