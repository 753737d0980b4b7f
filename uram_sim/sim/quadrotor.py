"""The quadrotor's physical parameters and its MuJoCo model (``assets/quadrotor/quadrotor.xml``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

GRAVITY_MPS2 = 9.81
QUADROTOR_XML = Path(__file__).resolve().parents[2] / "assets" / "quadrotor" / "quadrotor.xml"
ROTOR_SIGNS = (-1.0, 1.0, -1.0, 1.0)  # sign of each rotor's reaction torque about body z
ROTOR_ANGLES_RAD = (math.pi / 4, 3 * math.pi / 4, 5 * math.pi / 4, 7 * math.pi / 4)


@dataclass(frozen=True)
class QuadrotorParams:
    """A 1.5 kg X-frame quadrotor.

    Attributes:
        mass_kg: Total mass [kg].
        inertia_kgm2: Principal moments ``(Ixx, Iyy, Izz)`` [kg·m²] (X-frame: Ixx = Iyy).
        arm_length_m: Centre-to-rotor distance [m].
        thrust_to_weight: Maximum total thrust over weight; each rotor gives at most
            ``thrust_to_weight · m · g / 4`` [N].
        yaw_torque_per_thrust_m: Rotor reaction torque per newton of thrust [N·m/N].
        motor_time_constant_s: First-order lag from commanded to actual thrust [s].
        linear_drag_nspm: Linear aerodynamic drag coefficient, force = −c·v [N·s/m].
    """

    mass_kg: float = 1.5
    inertia_kgm2: tuple[float, float, float] = (0.02, 0.02, 0.035)
    arm_length_m: float = 0.23
    thrust_to_weight: float = 2.0
    yaw_torque_per_thrust_m: float = 0.016
    motor_time_constant_s: float = 0.025
    linear_drag_nspm: float = 0.25

    def __post_init__(self) -> None:
        for name in ("mass_kg", "arm_length_m", "yaw_torque_per_thrust_m", "motor_time_constant_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"QuadrotorParams.{name} must be positive, got {getattr(self, name)!r}")
        if not self.thrust_to_weight > 1.2:
            raise ValueError(f"thrust_to_weight={self.thrust_to_weight} cannot climb; use more than 1.2 (about 2)")
        if min(self.inertia_kgm2) <= 0:
            raise ValueError(f"inertia_kgm2 must be positive, got {self.inertia_kgm2!r}")
        if self.linear_drag_nspm < 0:
            raise ValueError(f"linear_drag_nspm must be >= 0, got {self.linear_drag_nspm!r}")

    @property
    def max_rotor_thrust_n(self) -> float:
        """Thrust limit of one rotor [N]."""
        return self.thrust_to_weight * self.mass_kg * GRAVITY_MPS2 / 4

    @property
    def hover_thrust_n(self) -> float:
        """Thrust of one rotor in hover [N]."""
        return self.mass_kg * GRAVITY_MPS2 / 4

    def rotor_positions_m(self) -> np.ndarray:
        """``(4, 2)`` plan positions of the rotors in the body frame [m]."""
        return np.array([[self.arm_length_m * math.cos(a), self.arm_length_m * math.sin(a)] for a in ROTOR_ANGLES_RAD])

    def allocation_matrix(self) -> np.ndarray:
        """``A`` with ``[f, Mx, My, Mz] = A @ thrusts``: collective thrust [N] and body torques [N·m]."""
        xy = self.rotor_positions_m()
        return np.vstack([np.ones(4), xy[:, 1], -xy[:, 0], np.array(ROTOR_SIGNS) * self.yaw_torque_per_thrust_m])


def quadrotor_spec(params: QuadrotorParams) -> mujoco.MjSpec:
    """The quadrotor's MjSpec from the asset file, with every physical number set from ``params``."""
    spec = mujoco.MjSpec.from_file(str(QUADROTOR_XML))
    body = spec.body("quadrotor")
    body.mass = params.mass_kg
    body.inertia = list(params.inertia_kgm2)
    body.explicitinertial = True
    xy = params.rotor_positions_m()
    for i in range(4):
        site = spec.site(f"rotor{i}")
        site.pos = [xy[i, 0], xy[i, 1], site.pos[2]]
        for kind in ("visual", "collision"):
            geom = spec.geom(f"prop{i}_{kind}")
            geom.pos = [xy[i, 0], xy[i, 1], geom.pos[2]]
        arm = spec.geom(f"arm{i}_visual")
        arm.fromto = [0, 0, 0, xy[i, 0], xy[i, 1], 0]
        motor = spec.actuator(f"rotor{i}")
        motor.gear = [0, 0, 1, 0, 0, ROTOR_SIGNS[i] * params.yaw_torque_per_thrust_m]
        motor.ctrlrange = [0.0, params.max_rotor_thrust_n]
        motor.dynprm = [params.motor_time_constant_s] + [0.0] * (len(motor.dynprm) - 1)
    return spec
