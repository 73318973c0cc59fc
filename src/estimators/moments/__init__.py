"""The moment-based estimators: MBE1 (a Luenberger observer on the first moment, eq. 21)
and MomentEKF (an extended Kalman filter on the moments 1..p, built on filterpy).

- :mod:`.mbe`: :class:`~estimators.moments.mbe.MBE1` and its gain.
- :mod:`.ekf`: :class:`~estimators.moments.ekf.MomentEKF`.
"""

from .ekf import MomentEKF
from .mbe import MBE1, mbe1_gain

__all__ = ["MBE1", "MomentEKF", "mbe1_gain"]
