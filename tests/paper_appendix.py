"""The paper's appendix closed forms (eqs. 31–43), typed in as printed, for cross-checking.

These are the paper's formulas, not the project's: the code computes from first principles
(eqs. 1–14 with 30) and the tests compare. Where they differ, docs/model.md says how.
"""

from __future__ import annotations

import math

import numpy as np


def rhos(n1: float, n2: float, th: float) -> tuple[float, float, float, float]:
    r1 = math.sqrt(n2**2 + 1)
    r3 = n1**2 + n2**2 + 1
    r2 = math.sqrt(math.cos(th) ** 2 * (n2**2 + 1) ** 2 + (math.sin(th) * math.sqrt(r3) - n1 * n2 * math.cos(th)) ** 2)
    r4 = n1 * math.cos(th) + n2 * math.sin(th) * math.sqrt(r3)
    return r1, r2, r3, r4


def jacobian_j(n1: float, n2: float) -> np.ndarray:  # eq. 32
    s3 = (n1**2 + n2**2 + 1) ** 1.5
    s = math.sqrt(n1**2 + n2**2 + 1)
    return np.array(
        [[1 / s - n1**2 / s3, -n1 * n2 / s3], [-n1 * n2 / s3, 1 / s - n2**2 / s3], [-n1 / s3, -n2 / s3]]
    )


def j_sigma(n1: float, n2: float) -> np.ndarray:  # eq. 34
    s2 = n1**2 + n2**2 + 1
    return np.array([[n2**2 + 1, -n1 * n2], [-n1 * n2, n1**2 + 1], [-n1, -n2]]) / s2


def j_m_inv(n1: float, n2: float) -> np.ndarray:  # eq. 38
    return np.array([[n1**2 + 1, n1 * n2], [n1 * n2, n2**2 + 1]])


def n_dot_eq37(n1: float, n2: float, tau: np.ndarray, beta: float) -> np.ndarray:
    s = math.sqrt(n1**2 + n2**2 + 1)
    z = np.array([n1, n2, 1]) / s
    zhat = np.array([[0, -z[2], z[1]], [z[2], 0, -z[0]], [-z[1], z[0], 0]])
    return s * beta * j_m_inv(n1, n2) @ (zhat @ tau)[:2]


def tau_xy(n1: float, n2: float, th: float, krr: float) -> tuple[float, float]:  # eqs. 39–40
    r1, r2, r3, _ = rhos(n1, n2, th)
    c, s = math.cos(th), math.sin(th)
    tx = (
        2 * krr * n1**2 * n2 * c**2
        - 2 * krr * n2 * s**2 * r3
        - krr * n1 * math.sin(2 * th) * math.sqrt(r3)
        + krr * n1 * n2**2 * math.sin(2 * th) * math.sqrt(r3)
    ) / (r1 * r2 * math.sqrt(r3))
    ty = 2 * krr * c * (n1 * c + n2 * s * math.sqrt(r3)) * r1 / (r2 * math.sqrt(r3))
    return tx, ty


def n_dot_eq41_42(n1: float, n2: float, th: float, beta: float, krr: float) -> np.ndarray:  # second lines
    r1, r2, r3, r4 = rhos(n1, n2, th)
    n1d = 2 * beta * krr * r4 / (r1 * r2) * (
        n1 * n2 * (n1 * n2 * math.cos(th) - math.sqrt(r3) * math.sin(th)) - math.cos(th) * (n1**2 + 1) * r1**2
    )
    n2d = -2 * beta * krr * r4 * r1 * math.sqrt(r3) * math.sin(th) / r2
    return np.array([n1d, n2d])


def n_dot_eq41_42_first_lines(n1: float, n2: float, th: float, beta: float, krr: float) -> np.ndarray:
    r1, r2, r3, _ = rhos(n1, n2, th)
    c, s = math.cos(th), math.sin(th)
    n1d = -(beta * krr * n1 * n2 / (r1 * r2)) * (
        n1 * math.sin(2 * th) * math.sqrt(r3) - 2 * n1**2 * n2 * c**2 + 2 * n2 * s**2 * r3
        - n1 * n2**2 * math.sin(2 * th) * math.sqrt(r3)
    ) - 2 * beta * krr * c * (n1 * c + n2 * s * math.sqrt(r3)) * (n1**2 + 1) * r1 / r2  # fmt: skip
    n2d = -2 * beta * krr * (n2 * s**2 * r1 * r3 + n1 * c * s * r1 * math.sqrt(r3)) / r2
    return np.array([n1d, n2d])


def v_dot_eq43(n1: float, n2: float, th: float, beta: float, krr: float) -> float:
    r1, r2, r3, r4 = rhos(n1, n2, th)
    return -2 * beta * krr * r3 * r4**2 / (r1 * r2)


def alpha_star_eq10_arctan(n1: float, n2: float, th: float) -> float:
    """Eq. 10 read literally: the principal arctangent of the ratio."""
    s = math.sqrt(n1**2 + n2**2 + 1)
    return math.atan((s * math.sin(th) - n1 * n2 * math.cos(th)) / ((1 + n2**2) * math.cos(th)))


def rotation_integral_bound_paper(n1: float, n2: float, omega: float) -> float:  # eq. 28, last line
    return -math.sqrt(n1**2 + n2**2 + 1) * math.pi * (n1**2 + n2**2) / omega
