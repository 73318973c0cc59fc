"""Cold-start candidates for the IBE: states whose exposure path could have made a streak.

Per axis, from the frame's marginal profile ``p`` along it (background removed):

1. the lit regions of ``p`` at rising thresholds (runs above each, gaps shorter than a few
   kernel widths closed): stray light the background guess missed is a region of its own
   rather than a bias of every moment, and the streak's bright turning points stand alone
   at a high threshold;
2. for each region, states whose path has that region's mean (eq. 14 inverted for the
   kernel: ``m_delta_1 = m_1``, ``m_delta_2 = m_2 - sigma^2``), spread over a fixed design
   scaled by the region's extent (:func:`mean_matched_states`);
3. every candidate scored at once against the profile, binned at two kernel widths: the
   path's occupancy histogram blurred by the kernel (:class:`BinnedProfile`), a cheap
   stand-in for rendering each one; the residual is scored after what a stiff smooth
   background could explain is removed from it, so neither stray light nor an error of
   the background guess under a long, dim streak decides the ranking.

The best few distinct candidates go on to Gauss-Newton.
"""

from __future__ import annotations

import numpy as np
from scipy.special import ndtr

__all__ = ["bright_regions", "region_moments", "mean_matched_states", "mean_ridge", "path_design", "BinnedProfile",
           "distinct"]

#: Damping of the mean constraint (:func:`mean_matched_states`) as a fraction of the path
#: metric's largest eigenvalue: the mean is matched to ``|Cs|^2 / (|Cs|^2 + ridge)`` of the
#: way, half where its sensitivity ``|Cs|`` is sqrt(0.1), about a third, of the path's
#: largest (an exposure over a whole oscillation period averages the mean away; an undamped
#: move would blow up there).
MEAN_RIDGE_FRACTION = 0.1
#: The fixed design's generator seed (the design is part of the method, not a random draw).
DESIGN_SEED = 12345
#: The design's scales (``|v|``, :func:`path_design`), log-uniform between these multiples of
#: the spread: a region's extent bounds the path's, the kernel width and background errors
#: blur it, so paths a fortieth of it are as likely as paths twice it.
DESIGN_MIN_SCALE = 0.025
DESIGN_MAX_SCALE = 2.0
#: Relative ridge of the path metric before its Cholesky factor (a state direction that no
#: exposed output sees is kept finite, not singular).
DESIGN_JITTER = 1e-12
#: Bins at least a pixel wide (a narrower kernel would bin finer than the data).
MIN_BIN_WIDTH = 1.0
#: Relative ridge of the binned background smoother's system: it stays solvable when the
#: basis has more functions than there are bins.
SMOOTHER_JITTER = 1e-9
#: :func:`distinct` picks among the best ``max(DISTINCT_POOL * count, DISTINCT_POOL_MIN)``
#: of the order (the distinct best lie among the best few hundred; the rest is not scanned).
DISTINCT_POOL = 50
DISTINCT_POOL_MIN = 200


def bright_regions(profile: np.ndarray, threshold: float, gap: float) -> list[tuple[int, int]]:
    """Runs ``[lo, hi]`` (inclusive pixel indices) where ``profile > threshold``, runs closer
    than ``gap`` pixels merged; the brightest-first order of their total light."""
    lit = np.flatnonzero(profile > threshold)
    if lit.size == 0:
        lit = np.array([int(np.argmax(profile))])
    breaks = np.flatnonzero(np.diff(lit) > gap)
    starts = np.concatenate([[lit[0]], lit[breaks + 1]])
    ends = np.concatenate([lit[breaks], [lit[-1]]])
    light = [float(np.sum(np.maximum(profile[s : e + 1], 0.0))) for s, e in zip(starts, ends)]
    order = np.argsort(light)[::-1]
    return [(int(starts[i]), int(ends[i])) for i in order]


def region_moments(profile: np.ndarray, lo: float, hi: float, origin: float, kernel_var: float):
    """Mean and variance of the path (pixels about ``origin``) from the profile on [lo, hi]:
    the light's moments less the kernel's (eq. 14 in one dimension)."""
    x = np.arange(profile.size, dtype=float)
    w = np.where((x >= lo) & (x <= hi), np.maximum(profile, 0.0), 0.0)
    total = float(w.sum())
    if total <= 0:
        return 0.5 * (lo + hi) - origin, 0.0
    mean = float(w @ x) / total
    var = float(w @ (x - mean) ** 2) / total - kernel_var
    return mean - origin, max(var, 0.0)


def mean_matched_states(O: np.ndarray, c: np.ndarray, mean: float, spread: float, design: np.ndarray,
                        ridge: float | None = None):
    """States x (M, n) whose exposed path ``O x + c`` averages ``mean``, spread by ``design``.

    ``design`` (M, n) is a fixed cloud in the path metric (unit RMS path); it is scaled by
    ``spread`` and moved along ``Cs = mean(O)`` onto the mean constraint. Where the mean
    hardly depends on the state (an exposure over a whole oscillation period averages it
    away) the move is damped (``ridge``, default :func:`mean_ridge`), not blown up.
    """
    X = design * spread
    cs = O.mean(axis=0)
    if ridge is None:
        ridge = mean_ridge(O)
    X = X + np.outer((mean - c.mean() - X @ cs) / (cs @ cs + ridge), cs)
    return X


def mean_ridge(O: np.ndarray) -> float:
    """The damping of the mean constraint: ``MEAN_RIDGE_FRACTION`` (a tenth) of the path
    metric's largest eigenvalue.

    Returns:
        The ridge (path units squared).
    """
    return MEAN_RIDGE_FRACTION * float(np.linalg.eigvalsh(O.T @ O / len(O))[-1])


def path_design(O: np.ndarray, count: int, seed: int = DESIGN_SEED) -> np.ndarray:
    """A fixed design of ``count`` states ``x = R^-1 v`` about the path scale.

    ``R`` is the Cholesky factor of the path metric (``R R^T = O^T O / Ne``), ``v`` random in
    direction with ``|v|`` log-uniform from ``DESIGN_MIN_SCALE`` (0.025) to
    ``DESIGN_MAX_SCALE`` (2). (The paths' RMS is ``|R^T R^-1 v|``: ``|v|`` only up to the
    metric's anisotropy, a factor of up to about 7 either way on the paper's FSM; ``R^-T v``
    would make it ``|v|``. The start-up is tuned with this design.)

    Returns:
        The design (count, n).
    """
    n = O.shape[1]
    gram = O.T @ O / len(O)
    R = np.linalg.cholesky(gram + DESIGN_JITTER * np.trace(gram) * np.eye(n))
    rng = np.random.default_rng(seed)  # a fixed design, not a random draw at run time
    z = rng.normal(size=(count, n))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    # path scales log-uniform from a fortieth to twice the scale (see DESIGN_MIN_SCALE)
    radius = np.exp(rng.uniform(np.log(DESIGN_MIN_SCALE), np.log(DESIGN_MAX_SCALE), size=(count, 1)))
    return np.linalg.solve(R, (z * radius).T).T


class BinnedProfile:
    """Predicted marginal profiles of many paths at once, binned at ``width`` pixels.

    A path of spot centres ``p_i`` lights bin ``b`` with ``L sum_i K[b_i, b]``, ``K`` the
    kernel's mass from each bin centre into each bin and ``L`` one step's total light.
    """

    def __init__(self, size: int, width: float, sigma: float, step_light: float, background=None):
        self.size = size
        self.width = max(MIN_BIN_WIDTH, float(width))
        self.nbins = int(np.ceil(size / self.width))
        edges = -0.5 + self.width * np.arange(self.nbins + 1)
        centres = 0.5 * (edges[:-1] + edges[1:])
        cdf = ndtr((edges[None, :] - centres[:, None]) / sigma)
        self.K = step_light * np.diff(cdf, axis=1)  # (nbins, nbins)
        self._edges0 = edges[0]
        self._pixel_bin = np.minimum((np.arange(size) - edges[0]) // self.width, self.nbins - 1).astype(int)
        # residuals are scored after removing what a smooth background could explain:
        # (I - S) r with S the stiff penalized smoother of the background basis ``(size, nb)``
        # binned (a guess of the background under a streak errs, a smoother of it does not)
        self.keep = None
        self._KP = None
        if background is not None and background.shape[1] > 1:
            Bb = np.stack([self.bin(col) for col in np.asarray(background, dtype=float).T], axis=1)
            G = Bb.T @ Bb
            n = G.shape[0]
            D = np.diff(np.eye(n), n=2, axis=0) if n >= 3 else np.zeros((0, n))
            lam = np.trace(G) / n  # one unit of second difference weighs like one function's data
            S = Bb @ np.linalg.solve(G + lam * (D.T @ D) + SMOOTHER_JITTER * lam * np.eye(n), Bb.T)
            self.keep = np.eye(self.nbins) - S

    def bin(self, profile: np.ndarray) -> np.ndarray:
        """A profile (size,) summed into the bins."""
        return np.bincount(self._pixel_bin, profile, minlength=self.nbins)

    def _histogram(self, positions: np.ndarray) -> np.ndarray:
        """Steps per bin (M, nbins + 2), the first and last columns off the sensor."""
        M, Ne = positions.shape
        nb2 = self.nbins + 2
        # positions beyond the sensor clipped to a bin's width or two off it: the edge columns
        b = np.floor((np.clip(positions, -2.0 * self.width, self.size + self.width) - self._edges0) / self.width)
        b = np.clip(b.astype(np.int64) + 1, 0, nb2 - 1)
        b += (np.arange(M) * nb2)[:, None]
        return np.bincount(b.ravel(), minlength=M * nb2).reshape(M, nb2).astype(float)

    def predict(self, positions: np.ndarray) -> np.ndarray:
        """Binned profiles (M, nbins) of paths ``positions`` (M, Ne) in pixel coordinates."""
        return self._histogram(positions)[:, 1:-1] @ self.K

    def scores(self, positions: np.ndarray, measured_bins: np.ndarray) -> np.ndarray:
        """Sum of squared binned residuals of each path (lower is better)."""
        if self._KP is None:
            KP = self.K if self.keep is None else self.K @ self.keep.T
            self._KP = np.vstack([np.zeros(self.nbins), KP, np.zeros(self.nbins)])  # off-sensor rows
        t = measured_bins if self.keep is None else self.keep @ measured_bins
        r = self._histogram(positions) @ self._KP - t[None, :]
        return np.einsum("mb,mb->m", r, r)


def distinct(paths: np.ndarray, order: np.ndarray, separation: float, count: int) -> list[int]:
    """The first ``count`` indices in ``order`` whose paths (M, Ne) are more than
    ``separation`` apart (RMS) from every one picked before (greedy, one vector pass a pick)."""
    top = np.asarray(order[: max(DISTINCT_POOL * count, DISTINCT_POOL_MIN)])
    cand = paths[top]
    nearest = np.full(len(top), np.inf)  # RMS distance to the closest pick so far
    picked: list[int] = []
    free = np.ones(len(top), dtype=bool)
    while len(picked) < count:
        ok = np.flatnonzero(free & (nearest > separation))
        if ok.size == 0:
            break
        k = int(ok[0])
        picked.append(int(top[k]))
        free[k] = False
        d = np.sqrt(np.mean((cand - cand[k]) ** 2, axis=1))
        np.minimum(nearest, d, out=nearest)
    return picked
