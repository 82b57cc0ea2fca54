"""Spherical linear interpolation of attitude quaternions (the article's slerp)."""

from __future__ import annotations

import math


def slerp(q0: tuple, q1: tuple, u: float) -> tuple[float, float, float, float]:
    """Spherical linear interpolation of unit quaternions (article: slerp(q1, q2, t)).

    ``sin((1-u)θ)/sin θ · q0 + sin(uθ)/sin θ · q1`` with ``cos θ = q0·q1`` along the shorter
    arc (``q1`` is negated when ``q0·q1 < 0``, the same rotation).  ``u`` outside [0, 1]
    extrapolates along the same geodesic.  θ is computed as ``2·atan2(|q0-q1|, |q0+q1|)``,
    accurate for nearly equal quaternions, where the formula tends to linear interpolation.
    """
    a0, b0, c0, d0 = q0
    a1, b1, c1, d1 = q1
    if a0 * a1 + b0 * b1 + c0 * c1 + d0 * d1 < 0.0:
        a1, b1, c1, d1 = -a1, -b1, -c1, -d1
    diff = math.sqrt((a0 - a1) ** 2 + (b0 - b1) ** 2 + (c0 - c1) ** 2 + (d0 - d1) ** 2)
    summ = math.sqrt((a0 + a1) ** 2 + (b0 + b1) ** 2 + (c0 + c1) ** 2 + (d0 + d1) ** 2)
    theta = 2.0 * math.atan2(diff, summ)  # angle between the 4-vectors
    s = math.sin(theta)
    if s < 1e-12:
        w0, w1 = 1.0 - u, u
    else:
        w0, w1 = math.sin((1.0 - u) * theta) / s, math.sin(u * theta) / s
    a, b, c, d = w0 * a0 + w1 * a1, w0 * b0 + w1 * b1, w0 * c0 + w1 * c1, w0 * d0 + w1 * d1
    n = math.sqrt(a * a + b * b + c * c + d * d)
    return a / n, b / n, c / n, d / n

