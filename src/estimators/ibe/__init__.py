"""The image-blur-based estimator (IBE): Gauss-Newton on the whole streak (eq. 32).

- :mod:`.estimator`: :class:`~estimators.ibe.estimator.IBE`, the estimator.
- :mod:`.settings`: its tuned internals, :class:`~estimators.ibe.settings.GaussNewtonSettings`
  and :class:`~estimators.ibe.settings.StartupSettings`, and the free kernel nuisance's
  :class:`~estimators.ibe.settings.NuisanceSettings`.
- :mod:`.problem`: the MAP cost over a window of frames, for one fit or a batch.
- :mod:`.solver`: the one Gauss-Newton solver of both, and the fits an update asks for.
- :mod:`.tracking`: the tracking state (window, cost record, contests).
- :mod:`.startup`: the cold start's candidate paths from one frame.
- :mod:`.background`: the unknown stray light as a smooth spline surface.
"""

from .estimator import IBE
from .settings import GaussNewtonSettings, NuisanceSettings, StartupSettings

__all__ = ["IBE", "GaussNewtonSettings", "NuisanceSettings", "StartupSettings"]
