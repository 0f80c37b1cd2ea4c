"""Reference rig parameters (SI units), one frozen dataclass.

The paper publishes no rig data; these representative values reproduce its first
bending eigenmode (G_c in eq. (19) implies omega_1^2 = 246.1 s^-2, 2 zeta_1 omega_1 = 0.228 s^-1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace


class ParameterError(ValueError):
    """A parameter is outside its documented range."""


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ParameterError(message)


@dataclass(frozen=True)
class RigParameters:
    """Geometry, materials, drives and sensors of the planar two-drive rig.

    Symbols follow the paper where it has one (s_i, alpha_i, q_e, T); the rest are named here.
    """

    # rails: both along x at y = 0, sled i at (x_i0 + s_i, 0)
    x_10: float = -0.20  # m
    x_20: float = 0.40  # m
    stroke: float = 0.30  # m, |s_i| <= stroke
    v_max: float = 2.0  # m/s, |s_i'| limit
    a_max: float = 30.0  # m/s^2, |s_i''| limit
    # long flexible link (steel), pinned to sled 1 at l = 0, angle alpha_1 from +x
    E: float = 210e9  # Pa
    rho: float = 7850.0  # kg/m^3
    L: float = 1.00  # m
    width: float = 0.040  # m
    thickness: float = 0.002  # m, bending in the plane
    n_elements: int = 200  # Hermite (Euler-Bernoulli) elements
    # revolute joint on the long link, mass carried by the short link's end
    l_J: float = 0.60  # m
    m_J: float = 0.05  # kg
    # short rigid link, pinned to sled 2, angle alpha_2
    l_2: float = 0.50  # m
    m_2: float = 0.30  # kg, uniform
    # end-effector at the tip l = L
    m_E: float = 0.35  # kg
    J_E: float = 2.0e-5  # kg m^2
    # stiffness-proportional damping D_e = beta K_e, beta = 2 zeta_1 / omega_1
    zeta_1: float = 0.0073
    # strain gauges (curvature) along the long link
    gauge_positions: tuple[float, ...] = (0.15, 0.30, 0.45)  # m
    # sled drives
    m_s: float = 4.0  # kg
    F_c: float = 15.0  # N, Coulomb friction
    b_v: float = 10.0  # N s/m, viscous friction
    # sample time
    T: float = 0.25e-3  # s

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "gauge_positions":
                continue
            _require(
                isinstance(value, (int, float)) and math.isfinite(value),
                f"RigParameters.{f.name} must be a finite number, got {value!r}",
            )
        positive = ("stroke", "v_max", "a_max", "E", "rho", "L", "width", "thickness",
                    "l_J", "l_2", "m_2", "m_s", "T")
        for name in positive:
            _require(getattr(self, name) > 0, f"RigParameters.{name} must be > 0, "
                     f"got {getattr(self, name)!r}")
        for name in ("m_J", "m_E", "J_E", "zeta_1", "F_c", "b_v"):
            _require(getattr(self, name) >= 0, f"RigParameters.{name} must be >= 0, "
                     f"got {getattr(self, name)!r}")
        _require(isinstance(self.n_elements, int) and self.n_elements >= 10,
                 f"RigParameters.n_elements must be an integer >= 10, got {self.n_elements!r}")
        _require(0 < self.l_J < self.L, f"RigParameters.l_J must lie in (0, L={self.L}), "
                 f"got {self.l_J}")
        joint_node = self.l_J / self.L * self.n_elements
        _require(abs(joint_node - round(joint_node)) < 1e-9,
                 f"RigParameters.l_J={self.l_J} must fall on an element node "
                 f"(multiple of L/n_elements={self.L / self.n_elements})")
        _require(self.zeta_1 < 1, f"RigParameters.zeta_1 must be < 1, got {self.zeta_1}")
        _require(len(self.gauge_positions) >= 1, "RigParameters.gauge_positions is empty")
        for g in self.gauge_positions:
            _require(isinstance(g, (int, float)) and 0 < g < self.L,
                     f"gauge position {g!r} must lie in (0, L={self.L}) m")
        _require(self.x_20 > self.x_10, "RigParameters.x_20 must be greater than x_10")

    # derived section properties
    @property
    def area(self) -> float:
        """Cross-section area A [m^2]."""
        return self.width * self.thickness

    @property
    def I_area(self) -> float:
        """Second moment of area for in-plane bending [m^4]."""
        return self.width * self.thickness**3 / 12.0

    @property
    def EI(self) -> float:
        """Bending stiffness [N m^2]."""
        return self.E * self.I_area

    @property
    def rhoA(self) -> float:
        """Mass per length [kg/m]."""
        return self.rho * self.area

    @property
    def joint_node(self) -> int:
        return int(round(self.l_J / self.L * self.n_elements))

    def with_mismatch(self, ei_scale: float = 1.0, ee_mass_scale: float = 1.0) -> RigParameters:
        """Rig with scaled bending stiffness and end-effector mass and inertia (truth only)."""
        _require(math.isfinite(ei_scale) and 0.5 <= ei_scale <= 2.0,
                 f"ei_scale must lie in [0.5, 2.0], got {ei_scale}")
        _require(math.isfinite(ee_mass_scale) and 0.5 <= ee_mass_scale <= 2.0,
                 f"ee_mass_scale must lie in [0.5, 2.0], got {ee_mass_scale}")
        return replace(self, E=self.E * ei_scale, m_E=self.m_E * ee_mass_scale,
                       J_E=self.J_E * ee_mass_scale)


HOME_POSE = (0.40, 0.80)  # m, end-effector home at rest
