"""Gains of the coupled error dynamics and their stability check (paper eq. 21-23;
docs/controller.md, "Gains and their check").

Closed-loop characteristic polynomials (errata fixed: eq. 23c has alpha_theta * K_z):

    x:  s^2 + K_u s + a_u K_x
    y:  s^3 + K_r s^2 + a_r K_psi s + a_psi a_r K_y
    z:  s^3 + K_q s^2 + K_theta s + a_theta K_z
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import NamedTuple

import numpy as np

__all__ = ["Gains", "Polynomial", "polynomials", "UnstableGains", "require_hurwitz", "GainsError"]


class GainsError(ValueError):
    """A gain that is not a finite number."""


class UnstableGains(ValueError):
    """A gain set whose closed-loop error dynamics are not Hurwitz; names the polynomials."""

    def __init__(self, unstable: list["Polynomial"]):
        self.unstable = unstable
        msg = "; ".join(
            f"p_c{p.axis} = {p.text()} has poles {p.poles_text()} (not all Re < 0)"
            for p in unstable)
        super().__init__(f"gains are not Hurwitz: {msg}")

    def __reduce__(self):
        return (UnstableGains, (self.unstable,))


@dataclass(frozen=True)
class Gains:
    """Feedback gains K (kinematic) and the alpha constants of eq. 10-12; defaults = paper."""

    K_x: float = 1.0
    K_u: float = 2.0
    K_y: float = 0.216
    K_psi: float = 1.08
    K_r: float = 1.8
    K_z: float = 0.125
    K_theta: float = 0.75
    K_q: float = 1.5
    alpha_u: float = 1.0
    alpha_psi: float = 1.5
    alpha_theta: float = 1.5
    alpha_r: float = 1.5

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise GainsError(f"gain {f.name} must be a finite number, got {v!r}")

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_poles(cls, px: float, py: float, pz: float, **alphas: float) -> "Gains":
        """The paper's design: K's are the coefficients of (s+px)^2, (s+py)^3, (s+pz)^3."""
        return cls(K_u=2 * px, K_x=px * px, K_r=3 * py, K_psi=3 * py * py, K_y=py ** 3,
                   K_q=3 * pz, K_theta=3 * pz * pz, K_z=pz ** 3, **alphas)


class Polynomial(NamedTuple):
    axis: str  # "x", "y" or "z"
    coeffs: tuple[float, ...]  # highest power first
    poles: tuple[complex, ...]

    @property
    def hurwitz(self) -> bool:
        return all(p.real < 0 for p in self.poles)

    def text(self) -> str:
        deg = len(self.coeffs) - 1
        terms = []
        for i, c in enumerate(self.coeffs):
            k = deg - i
            s = "" if k == 0 else ("s" if k == 1 else f"s^{k}")
            terms.append(s if (c == 1 and s) else f"{c:.6g}{('*' + s) if s else ''}")
        return " + ".join(terms)

    def poles_text(self) -> str:
        out = []
        for p in sorted(self.poles, key=lambda z: (z.real, z.imag)):
            if abs(p.imag) < 1e-12:
                out.append(f"{p.real:.3f}")
            else:
                out.append(f"{p.real:.3f}{p.imag:+.3f}i")
        return "[" + ", ".join(out) + "]"


def polynomials(g: Gains) -> tuple[Polynomial, Polynomial, Polynomial]:
    cx = (1.0, g.K_u, g.alpha_u * g.K_x)
    cy = (1.0, g.K_r, g.alpha_r * g.K_psi, g.alpha_psi * g.alpha_r * g.K_y)
    cz = (1.0, g.K_q, g.K_theta, g.alpha_theta * g.K_z)
    return tuple(Polynomial(a, c, tuple(complex(r) for r in np.roots(c)))  # type: ignore[return-value]
                 for a, c in (("x", cx), ("y", cy), ("z", cz)))


def require_hurwitz(g: Gains) -> tuple[Polynomial, Polynomial, Polynomial]:
    polys = polynomials(g)
    bad = [p for p in polys if not p.hurwitz]
    if bad:
        raise UnstableGains(bad)
    return polys
