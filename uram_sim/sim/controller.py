"""Geometric SE(3) tracking controller (Lee, Leok & McClamroch, CDC 2010) with motor mixing.

Position and velocity errors give a desired force; its direction is the desired body z
axis and its projection on the current z axis the collective thrust. The attitude error
on SO(3) gives body torques. Mixing inverts the allocation matrix with saturation that
keeps collective thrust first, roll/pitch torque second and yaw torque last, as flight
stacks do: losing yaw authority is harmless, losing thrust or attitude is a crash.

The loop runs once per control period in Python, so it is written for speed in plain
scalar arithmetic: numpy calls on 3-vectors cost microseconds each.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from uram_sim.sim.quadrotor import GRAVITY_MPS2, QuadrotorParams


@dataclass(frozen=True)
class ControllerGains:
    """Gains of the geometric controller.

    Attributes:
        position: k_x [N/m] per kg of mass (multiplied by the mass).
        velocity: k_v [N·s/m] per kg of mass.
        attitude: k_R [N·m/rad] per kg·m² of inertia, per axis (roll, pitch, yaw).
        rate: k_Ω [N·m·s/rad] per kg·m² of inertia, per axis.
        max_tilt_deg: The desired thrust direction is kept within this angle of vertical [deg].
    """

    position: float = 6.0
    velocity: float = 5.0
    attitude: tuple[float, float, float] = (300.0, 300.0, 60.0)
    rate: tuple[float, float, float] = (30.0, 30.0, 14.0)
    max_tilt_deg: float = 35.0


class GeometricController:
    """Thrusts of the four rotors [N] from the state and a reference.

    Args:
        params: The quadrotor (mass, inertia, allocation, thrust limits, drag).
        gains: Controller gains.
    """

    def __init__(self, params: QuadrotorParams, gains: ControllerGains | None = None) -> None:
        self.params = params
        self.gains = gains or ControllerGains()
        g = self.gains
        m = params.mass_kg
        self._kx, self._kv = g.position * m, g.velocity * m
        inertia = params.inertia_kgm2
        self._kr = tuple(k * j for k, j in zip(g.attitude, inertia, strict=True))
        self._kw = tuple(k * j for k, j in zip(g.rate, inertia, strict=True))
        self._inertia = tuple(inertia)
        # thrusts = mixer @ [f, Mx, My, Mz], as nested lists: the loop is scalar Python
        self._mixer = np.linalg.inv(params.allocation_matrix()).tolist()
        self._t_max = params.max_rotor_thrust_n
        self._tan_max_tilt = math.tan(math.radians(g.max_tilt_deg))
        self._weight = m * GRAVITY_MPS2

    def thrusts(
        self,
        pos: Sequence[float],
        vel: Sequence[float],
        rot: Sequence[float],
        omega_body: Sequence[float],
        pos_ref: Sequence[float],
        vel_ref: Sequence[float],
        acc_ref: Sequence[float],
        yaw_ref: float = 0.0,
    ) -> list[float]:
        """Rotor thrusts [N] (4) for the state and the reference.

        Args:
            pos: Position [m]. vel: velocity [m/s], world frame.
            rot: Body-to-world rotation, 9 values row-major (as ``mju_quat2Mat`` writes it).
            omega_body: Angular velocity [rad/s], body frame.
            pos_ref, vel_ref, acc_ref: Reference position [m], velocity [m/s], acceleration [m/s²].
            yaw_ref: Reference heading [rad].
        """
        px, py, pz = pos[0], pos[1], pos[2]
        vx, vy, vz = vel[0], vel[1], vel[2]
        kx, kv, m, c = self._kx, self._kv, self.params.mass_kg, self.params.linear_drag_nspm
        # desired force: feedback, gravity, feed-forward acceleration and the known linear drag
        fx = -kx * (px - pos_ref[0]) - kv * (vx - vel_ref[0]) + m * acc_ref[0] + c * vel_ref[0]
        fy = -kx * (py - pos_ref[1]) - kv * (vy - vel_ref[1]) + m * acc_ref[1] + c * vel_ref[1]
        fz = -kx * (pz - pos_ref[2]) - kv * (vz - vel_ref[2]) + m * acc_ref[2] + c * vel_ref[2] + self._weight
        fz = max(fz, 0.2 * self._weight)
        # tilt limit: shrink the horizontal part, never the vertical one
        horiz, max_horiz = math.hypot(fx, fy), fz * self._tan_max_tilt
        if horiz > max_horiz:
            fx, fy = fx * max_horiz / horiz, fy * max_horiz / horiz
        norm = math.sqrt(fx * fx + fy * fy + fz * fz)
        b3x, b3y, b3z = fx / norm, fy / norm, fz / norm
        cy, sy = math.cos(yaw_ref), math.sin(yaw_ref)
        b2x, b2y, b2z = -b3z * sy, b3z * cy, b3x * sy - b3y * cy  # b3 × (cos ψ, sin ψ, 0)
        n2 = math.sqrt(b2x * b2x + b2y * b2y + b2z * b2z)
        b2x, b2y, b2z = b2x / n2, b2y / n2, b2z / n2
        b1x, b1y, b1z = b2y * b3z - b2z * b3y, b2z * b3x - b2x * b3z, b2x * b3y - b2y * b3x
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = (
            rot[0],
            rot[1],
            rot[2],
            rot[3],
            rot[4],
            rot[5],
            rot[6],
            rot[7],
            rot[8],
        )
        collective = fx * r02 + fy * r12 + fz * r22
        # attitude error e_R = ½ vee(R_dᵀR − RᵀR_d); (R_dᵀR)_ij = b_i · R[:, j]
        e21 = b3x * r01 + b3y * r11 + b3z * r21
        e12 = b2x * r02 + b2y * r12 + b2z * r22
        e02 = b1x * r02 + b1y * r12 + b1z * r22
        e20 = b3x * r00 + b3y * r10 + b3z * r20
        e10 = b2x * r00 + b2y * r10 + b2z * r20
        e01 = b1x * r01 + b1y * r11 + b1z * r21
        ex, ey, ez = 0.5 * (e21 - e12), 0.5 * (e02 - e20), 0.5 * (e10 - e01)
        wx, wy, wz = omega_body[0], omega_body[1], omega_body[2]
        (jx, jy, jz), (krx, kry, krz), (kwx, kwy, kwz) = self._inertia, self._kr, self._kw
        # M = −k_R e_R − k_Ω Ω + Ω × JΩ
        mx = -krx * ex - kwx * wx + (wy * jz * wz - wz * jy * wy)
        my = -kry * ey - kwy * wy + (wz * jx * wx - wx * jz * wz)
        mz = -krz * ez - kwz * wz + (wx * jy * wy - wy * jx * wx)
        return self.mix(collective, mx, my, mz)

    def mix(self, collective_n: float, mx: float, my: float, mz: float) -> list[float]:
        """Rotor thrusts [N] for a collective thrust [N] and body torques [N·m], saturated by priority."""
        t_max = self._t_max
        collective_n = min(max(collective_n, 0.0), 4 * t_max)
        base = [row[0] * collective_n for row in self._mixer]
        roll_pitch = [row[1] * mx + row[2] * my for row in self._mixer]
        yaw = [row[3] * mz for row in self._mixer]
        s = _fit(base, roll_pitch, t_max)
        out = [b + s * r for b, r in zip(base, roll_pitch, strict=True)]
        s = _fit(out, yaw, t_max)
        return [min(max(o + s * y, 0.0), t_max) for o, y in zip(out, yaw, strict=True)]


def _fit(base: list[float], delta: list[float], t_max: float) -> float:
    """Largest s in [0, 1] with 0 <= base + s·delta <= t_max for every rotor."""
    s = 1.0
    for b, dv in zip(base, delta, strict=True):
        if dv > 0 and b + dv > t_max:
            s = min(s, max(0.0, (t_max - b) / dv))
        elif dv < 0 and b + dv < 0:
            s = min(s, max(0.0, -b / dv))
    return s
