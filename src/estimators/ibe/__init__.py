"""The image-blur-based estimator (IBE): Gauss-Newton on the whole streak (eq. 32).

- :mod:`.estimator`: :class:`~estimators.ibe.estimator.IBE`, the estimator.
- :mod:`.startup`: the cold start's candidate paths from one frame.
- :mod:`.background`: the unknown stray light as a smooth spline surface.
"""

from .estimator import IBE

__all__ = ["IBE"]
