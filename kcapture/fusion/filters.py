"""A constant-velocity Kalman filter per joint: low latency (no lag on steady motion), and the
prediction the robust fusion weighs observations against.

State per joint: position p (3,) m and velocity v (3,) m/s, the three axes independent and sharing
one 2x2 covariance. Motion model: white acceleration noise of spectral density `accel_psd`
(m^2/s^3), i.e. Q = accel_psd [[dt^3/3, dt^2/2], [dt^2/2, dt]] per axis. Measurement: the fused
position with variance `var` (m^2) per joint, from the fusion weights. A joint without a measurement
coasts on its velocity for at most `max_coast_s`, then is forgotten (NaN) until measured again.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

INIT_SPEED_SIGMA: Final = 1.0  # m/s, prior spread of a joint's velocity when it first appears


@dataclass(frozen=True)
class KalmanParams:
    """accel_psd (n,) or scalar, m^2/s^3: larger follows fast limbs, smaller smooths more;
    max_coast_s: how long a joint is predicted without a measurement; max_dt_s: a longer gap
    restarts the filter."""

    accel_psd: float | tuple[float, ...] = 8.0
    max_coast_s: float = 0.25
    max_dt_s: float = 0.5


class JointKalman:
    """Constant-velocity Kalman filters for n joints (n = 25 for a body)."""

    def __init__(self, n: int, params: KalmanParams = KalmanParams()):
        self.params = params
        self.q = np.broadcast_to(np.asarray(params.accel_psd, np.float64), (n,)).copy()
        self.p = np.full((n, 3), np.nan)
        self.v = np.zeros((n, 3))
        self.cov = np.zeros((n, 3))  # P00, P01, P11 per joint
        self.last_seen = np.full(n, -np.inf)
        self.t: float | None = None

    def predict(self, t: float) -> np.ndarray:
        """Predicted positions (n, 3) at world time t (s), NaN for unknown joints; no state change."""
        if self.t is None or t - self.t > self.params.max_dt_s:
            return np.full_like(self.p, np.nan)
        return self.p + self.v * (t - self.t)

    def update(self, t: float, z: np.ndarray, var: np.ndarray) -> np.ndarray:
        """Advance to t and fuse measurements z (n, 3) with variance var (n,) m^2 (NaN z = none).

        Returns the filtered positions (n, 3), NaN where a joint is unknown.
        """
        if self.t is None or t - self.t > self.params.max_dt_s or t < self.t:
            self.p[:] = np.nan
            self.last_seen[:] = -np.inf
            dt = 0.0
        else:
            dt = t - self.t
        self.t = t
        q = self.q
        p00, p01, p11 = self.cov.T
        self.p = self.p + self.v * dt
        p00 = p00 + 2 * dt * p01 + dt * dt * p11 + q * dt**3 / 3
        p01 = p01 + dt * p11 + q * dt**2 / 2
        p11 = p11 + q * dt
        seen = np.isfinite(z).all(-1) & np.isfinite(var)
        known = np.isfinite(self.p).all(-1)
        new = seen & ~known
        upd = seen & known
        s = p00 + np.where(upd, var, 1.0)
        k0, k1 = np.where(upd, p00 / s, 0.0), np.where(upd, p01 / s, 0.0)
        innov = np.where(upd[:, None], z - self.p, 0.0)
        self.p = np.where(upd[:, None], self.p + k0[:, None] * innov, self.p)
        self.v = np.where(upd[:, None], self.v + k1[:, None] * innov, self.v)
        p00, p01, p11 = (1 - k0) * p00, (1 - k0) * p01, p11 - k1 * p01
        self.p[new] = z[new]
        self.v[new] = 0.0
        p00, p01 = np.where(new, var, p00), np.where(new, 0.0, p01)
        p11 = np.where(new, INIT_SPEED_SIGMA**2, p11)
        self.cov = np.stack([p00, p01, p11], axis=-1)
        self.last_seen[seen] = t
        lost = t - self.last_seen > self.params.max_coast_s
        self.p[lost] = np.nan
        self.v[lost] = 0.0
        return self.p.copy()
