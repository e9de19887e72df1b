"""Rigid rotation of the held object about the grip axis, with torsional stick-slip friction.

    I·φ̈ = m·g·r_c·cos φ − τ_f

φ is the long axis' angle below horizontal (rad), α = φ − φ0 the relative angle. The two pads hold
the object by friction: it sticks while |m·g·r_c·cos φ| ≤ 2·μ_s·N·ρ and slips with
τ_f = 2·μ(ω)·N·ρ·sign ω + c·ω otherwise (ρ the footprint's effective friction radius, m; N the
normal force of each jaw, N). Silicone pads are velocity-strengthening, as rubber is at low
sliding rates: from μ_k at slip onset μ(ω) rises toward ``strengthening``·μ_s (rate ``omega_c``).
That lets a slightly loosened grip creep the object round at a controllable speed (the paper's
Angle-Goal collection), while a wide opening still swings it at hundreds of °/s (Rotate-To-Stop). Relative angles stay in [0, π]: past that the object would strike the
gripper body, which we model as an inelastic stop.
"""

from __future__ import annotations

import dataclasses
import math

from fusion.sim.objects import G_M_S2, ObjectSpec



@dataclasses.dataclass(frozen=True)
class FrictionConfig:
    """Slip friction's rate dependence, shared by every object (rates rad/s), and a small
    rate-proportional loss in the contact (N·m·s/rad)."""

    strengthening: float = 1.7
    omega_c: float = 1.0
    viscous: float = 2e-5


@dataclasses.dataclass(frozen=True)
class PivotParams:
    """The constants of one pivot: inertia kg·m², gravity gain m·g·r_c N·m, friction radius m."""

    inertia: float
    gravity_torque: float
    friction_radius: float
    mu_static: float
    mu_kinetic: float
    friction: FrictionConfig = FrictionConfig()

    def mu_slip(self, omega: float) -> float:
        """Sliding friction coefficient at rate ω (rad/s)."""
        f = self.friction
        rise = 1.0 - math.exp(-abs(omega) / f.omega_c)
        return self.mu_kinetic + (f.strengthening * self.mu_static - self.mu_kinetic) * rise

    @classmethod
    def for_object(cls, obj: ObjectSpec, *, friction_radius_m: float, friction: FrictionConfig) -> PivotParams:
        return cls(
            inertia=obj.inertia_kg_m2,
            gravity_torque=obj.mass_kg * G_M_S2 * obj.grip_to_com_m,
            friction_radius=friction_radius_m,
            mu_static=obj.mu_static,
            mu_kinetic=obj.mu_kinetic,
            friction=friction,
        )

    def holding_force(self, phi: float) -> float:
        """The normal force per jaw (N) at which static friction just holds the object at angle φ."""
        return abs(self.gravity_torque * math.cos(phi)) / (2.0 * self.mu_static * self.friction_radius)


@dataclasses.dataclass
class PivotState:
    """Mutable physical state: angle φ (rad), rate ω (rad/s), last acceleration (rad/s²), stick flag,
    and the friction torque the pads transmit (N·m, positive resisting a fall)."""

    phi: float
    phi0: float
    omega: float = 0.0
    accel: float = 0.0
    stuck: bool = True
    torque: float = 0.0

    @property
    def alpha(self) -> float:
        return self.phi - self.phi0

    def energy(self, params: PivotParams) -> float:
        """Kinetic plus potential energy (J), potential zero at the grip height."""
        return 0.5 * params.inertia * self.omega**2 - params.gravity_torque * math.sin(self.phi)


def step(state: PivotState, params: PivotParams, *, normal_force: float, dt: float) -> None:
    """Advance ``state`` by ``dt`` seconds with per-jaw normal force ``normal_force`` (N), in place.

    Semi-implicit Euler; a slip that would reverse ω within the step sticks instead when static
    friction can hold (friction cannot drive motion, only stop it).
    """
    tau_g = params.gravity_torque * math.cos(state.phi)
    capacity = 2.0 * params.mu_static * normal_force * params.friction_radius
    if state.stuck and abs(tau_g) <= capacity:
        state.omega, state.accel, state.torque = 0.0, 0.0, tau_g
        return
    kinetic = 2.0 * params.mu_slip(state.omega) * normal_force * params.friction_radius
    direction = math.copysign(1.0, state.omega) if state.omega != 0.0 else math.copysign(1.0, tau_g)
    tau_f = direction * kinetic + params.friction.viscous * state.omega
    omega = state.omega + (tau_g - tau_f) / params.inertia * dt
    if omega * direction <= 0.0 and abs(tau_g) <= capacity:
        state.omega, state.accel, state.stuck, state.torque = 0.0, -state.omega / dt, True, tau_g
        return
    state.accel = (omega - state.omega) / dt
    state.omega, state.stuck, state.torque = omega, False, tau_f
    state.phi += omega * dt
    if not 0.0 <= state.alpha <= math.pi:
        state.phi = state.phi0 + min(max(state.alpha, 0.0), math.pi)
        state.omega, state.stuck = 0.0, True
