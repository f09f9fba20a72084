"""Interpolation between hand states: linear in position and joints, slerp in orientation."""

from __future__ import annotations

import numpy as np

from adadex_drake.hand.state import HandState


def smoothstep(u: float) -> float:
    """C1 ease-in/ease-out on [0, 1]: zero velocity at both ends, so PD targets start and stop gently."""
    u = min(1.0, max(0.0, u))
    return u * u * (3.0 - 2.0 * u)


def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions (w x y z), shortest way round."""
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(d)
    return (np.sin((1 - u) * theta) * q0 + np.sin(u * theta) * q1) / np.sin(theta)


def interpolate(a: HandState, b: HandState, u: float) -> HandState:
    """The hand state a fraction u in [0, 1] of the way from a to b."""
    u = min(1.0, max(0.0, u))
    return HandState(a.p + u * (b.p - a.p), slerp(a.q, b.q, u), a.j + u * (b.j - a.j))
