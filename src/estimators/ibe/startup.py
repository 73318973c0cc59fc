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

The best few distinct candidates go on to Gauss-Newton. A second family, the moment shell
(:func:`moment_shell`), matches the path's variance as well as its mean, from the moments of
the whole lit extent: on a plant that rings through the exposure (a stiff mirror behind a
lag) the paths of one mean and spread lie on a thin shell the design's cloud barely meets,
and the streak's brightest regions are its turning points, not its mean. :class:`CandidateSearch` holds an
estimator's fixed designs and binned profile models and makes the candidates of a frame;
its constants are a :class:`~estimators.ibe.settings.StartupSettings`. (A clean frame whose
best fit still leaves light unexplained is searched again wider, scored on the frame as it
is: a streak drawn over most of the sensor is light a smooth background would explain.)

Weakly observable states: a mode of the plant a frame forgets (an actuator lag) and that
the frame informs weakly is kept at the prior (:func:`fast_projector`, :func:`prior_kept`,
the consider update), not moved by the frame's noise.
"""

from __future__ import annotations

import numpy as np
from scipy.special import ndtr

from blur_env.moments import kernel_moment_function

__all__ = ["bright_regions", "region_moments", "mean_matched_states", "mean_ridge", "path_design", "BinnedProfile",
           "distinct", "path_coordinates", "CandidateSearch", "fast_projector", "prior_kept", "moment_shell",
           "shell_directions", "descend", "path_moves"]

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
#: A mode of the frame-to-frame map ``As`` whose eigenvalue is below this in magnitude is
#: forgotten within a frame (an actuator lag of 50 /s keeps ``exp(-20)`` of itself over the
#: paper's 0.4 s frame period): its value at a frame start is the inputs' and the process
#: noise's, so no frame's evidence on it accumulates (:func:`fast_projector`).
FAST_MODE = 0.05
#: A fast mode the frame informs less than this many times its prior's information is
#: kept at its prior (:func:`prior_kept`). Its prior is the inputs' drive and the process
#: noise ``Q``, and the default ``Q`` (``1e-4 P0``) is a convention, not a measured
#: disturbance: where the truth is calmer than it, the frame's noise is all a move of the
#: mode carries (a frame that informs it ``r`` times its prior moves it by ``r / (1 + r)``
#: of its innovation). Measured ratios of the actuator behind a 20-200 /s lag: 0.05-0.7 (a
#: stiff mirror's: 0.8-2.7); MomentEKF's own: at most 0.04, so on a truth that follows ``Q``
#: the kept mode is within 2 % of its error.
WEAK_INFORMATION = 10.0
#: The moment shell's points (:func:`moment_shell`) are this many kernel sigmas apart (RMS
#: path) along the shell and across its radii: a path's binned score tells paths a kernel
#: width apart, and Gauss-Newton converges from one.
SHELL_SPACING = 1.0
#: ... with at least ``SHELL_DIRECTIONS`` and at most ``SHELL_MAX_DIRECTIONS`` directions a
#: radius (:func:`shell_directions`; a sphere, four or more states an axis, has the least)
#: ...
SHELL_DIRECTIONS = 64
SHELL_MAX_DIRECTIONS = 512
#: ... and radii from ``SHELL_LOW`` to ``SHELL_HIGH`` times the path's measured standard
#: deviation (the background's guess and the noise bias the measured spread by some
#: percent, and a path that leaves the sensor shows less of it), at least 3, at most
#: ``SHELL_MAX_RADII``.
SHELL_LOW = 0.8
SHELL_HIGH = 1.25
SHELL_MAX_RADII = 12
#: The shell's candidates kept per axis, paths at least ``SHELL_PICK_SEPARATION`` kernel
#: sigmas apart (RMS), best by the binned score: ranked again by the frame itself (one render
#: each, :meth:`CandidateSearch.rank_by_frame`), the first ``SHELL_PICKS`` go on to a
#: Gauss-Newton fit each (to ``SHELL_FIT_NEAR``). Many paths of one mean and spread light the sensor alike (the
#: occupancy of a ringing path hardly depends on the phase its turning points are reached
#: at): the binned score, two kernel sigmas a bin, ranks a path 5 px off behind ones 55 px
#: off, the frame does not (measured on a mirror 4x the paper's frequency behind a lag).
SHELL_KEPT = 32
SHELL_PICK_SEPARATION = 1.0
SHELL_PICKS = 8
#: On a 2-D sensor the best ``SHELL_JOINT`` of each axis are combined (ranked by the frame).
SHELL_JOINT = 6
#: The shell's picks are fitted coarsely, but to within this many standard deviations, not
#: the solver's ``near`` (10): a bright streak's standard deviations are a few pixels of
#: path, where a ringing path's cost is far from its quadratic model (measured: a pick 11 px
#: off stopped within 10 at 80 above the minimum it goes on to, ranked behind a wrong one;
#: fitted to the end, each pick costs 5x as much).
SHELL_FIT_NEAR = 3.0
#: Before the picks, the best ``SHELL_SEEDS`` shell points at least a kernel sigma apart each
#: descend the binned score (:func:`descend`): ``SHELL_MOVES`` fixed directions in the path
#: metric, at each of ``SHELL_SCALES`` kernel sigmas (RMS path) ``SHELL_ROUNDS`` times. Paths
#: of one mean and spread light the sensor alike (the occupancy of a ringing path hardly
#: depends on the phase its turning points are reached at), so a shell point a kernel width
#: off the true path scores worse than paths far off at minima of their own (measured, a
#: stiff mirror behind a lag: points 11 px off ranked 55th-150th); each basin settled, the
#: true path's is the deepest (the same mirror: first on 6 of 7 frames, its path 2-13 px
#: off).
SHELL_SEEDS = 128
SHELL_MOVES = 8
SHELL_SCALES = (2.0, 1.0, 0.5, 0.25)
SHELL_ROUNDS = 2
#: A state direction whose change of the path's spread is below this fraction of the largest
#: is left out of the shell (no frame sees it: its value is the prior's business).
SHELL_RANK = 1e-6
#: The shell's mean is matched exactly, up to this relative ridge (numerical only: where the
#: mean hardly depends on the state the variance's constraint bounds the shell, unlike the
#: design's cloud, whose move onto the mean :data:`MEAN_RIDGE_FRACTION` damps; that damping
#: would put a stiff mirror's shell 20 px RMS off its path).
SHELL_RIDGE = 1e-9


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


def mean_matched_states(O: np.ndarray, c: np.ndarray, mean, spread, design: np.ndarray,
                        ridge: float | None = None):
    """States x (M, n) whose exposed path ``O x + c`` averages ``mean``, spread by ``design``.

    ``design`` (M, n) is a fixed cloud in the path metric (unit RMS path); it is scaled by
    ``spread`` and moved along ``Cs = mean(O)`` onto the mean constraint::

        x = s v + Cs (m - mean(c) - s v . Cs) / (|Cs|^2 + ridge)

    Where the mean hardly depends on the state (an exposure over a whole oscillation period
    averages it away) the move is damped (``ridge``, default :func:`mean_ridge`), not blown up.

    Args:
        O: (Ne, n) the exposed path's map of the state.
        c: (Ne,) the inputs' part.
        mean: the mean ``m``: a number, or one per design row (M,) (many seeds' clouds at once).
        spread: the scale ``s``: a number, or one per design row (M,).
        design: (M, n) the cloud ``v``.
        ridge: the mean's damping (path units squared).

    Returns:
        The states (M, n).
    """
    spread = np.asarray(spread, dtype=float)
    X = design * (spread[:, None] if spread.ndim else spread)
    cs = O.mean(axis=0)
    if ridge is None:
        ridge = mean_ridge(O)
    X = X + np.outer((mean - c.mean() - X @ cs) / (cs @ cs + ridge), cs)
    return X


def path_coordinates(O: np.ndarray) -> np.ndarray:
    """The map ``T`` (n, k) of states to coordinates whose RMS distance over their ``k``
    components is the RMS distance of the exposed paths ``O x`` (Ne,) over the exposure:
    ``T = R^T sqrt(k / Ne)``, ``O = Q R`` (thin QR, ``Q`` orthonormal: ``|O dx| = |R dx|``).
    :func:`distinct` of ``X T`` (M, k) picks what it picks of the paths ``X O^T + c`` (M, Ne),
    the inputs' part ``c`` shared, at ``k / Ne`` of the work (the paths' distances up to
    rounding).

    Returns:
        ``T`` (n, k), ``k = min(Ne, n)``.
    """
    R = np.linalg.qr(O, mode="r")  # (k, n)
    return R.T * np.sqrt(R.shape[0] / O.shape[0])


def mean_ridge(O: np.ndarray) -> float:
    """The damping of the mean constraint: ``MEAN_RIDGE_FRACTION`` (a tenth) of the path
    metric's largest eigenvalue.

    Returns:
        The ridge (path units squared).
    """
    return MEAN_RIDGE_FRACTION * float(np.linalg.eigvalsh(O.T @ O / len(O))[-1])


def shell_directions(dim: int, count: int = SHELL_DIRECTIONS, seed: int = DESIGN_SEED) -> np.ndarray:
    """Fixed unit directions in ``dim`` dimensions: ``+-1`` in one, ``count`` evenly spaced
    on the circle in two, ``count`` drawn once (the fixed ``seed``) on the sphere beyond.

    Returns:
        The directions (m, dim); one empty row where ``dim`` is 0.
    """
    if dim == 0:
        return np.zeros((1, 0))
    if dim == 1:
        return np.array([[1.0], [-1.0]])
    if dim == 2:
        t = 2.0 * np.pi * np.arange(count) / count
        return np.stack([np.cos(t), np.sin(t)], axis=1)
    z = np.random.default_rng(seed).normal(size=(count, dim))  # a fixed design, not a run-time draw
    return z / np.linalg.norm(z, axis=1, keepdims=True)


def moment_shell(O: np.ndarray, c: np.ndarray, mean: float, var: float, spacing: float,
                 ridge: float | None = None) -> np.ndarray:
    """States x (M, n) whose exposed path ``p = O x + c`` (Ne,) has the mean ``mean`` and
    the variance ``f^2 var``, ``f`` from ``SHELL_LOW`` to ``SHELL_HIGH``: the paths one
    frame's first two moments allow (eq. 14 with the kernel's moments removed, as
    :func:`region_moments`), about ``spacing`` apart (RMS path).

    With ``Cs = mean(O)``, the centred map ``Oc = O - 1 Cs^T`` and ``cc = c - mean(c)``,
    the mean's constraint is the plane ``x = x_m + N z`` (``N`` an orthonormal basis of
    ``Cs``'s null space, ``x_m = Cs (mean - mean(c)) / (|Cs|^2 + ridge)``, the ridge tiny),
    on which the variance is ``|A z + b|^2`` with ``A = Oc N / sqrt(Ne)`` and
    ``b = (Oc x_m + cc) / sqrt(Ne)``.
    With ``A = U S W^T`` and ``z* = -W S^-1 U^T b`` (the least spread, ``v0``)::

        z = z* + W S^-1 u r,     var(z) = v0 + r^2,     r = sqrt(max(f^2 var - v0, 0))

    for the unit directions ``u`` of :func:`shell_directions` (directions whose singular
    value is below ``SHELL_RANK`` of the largest are left out: no path sees them). Two
    directions ``u, u'`` at one ``r`` are paths ``r |u - u'|`` apart (RMS): on a circle,
    ``2 pi r / spacing`` directions are ``spacing`` apart.

    Args:
        O: (Ne, n) the exposed path's map of the state.
        c: (Ne,) the inputs' part of the path.
        mean: the path's mean to match.
        var: its variance to match (>= 0).
        spacing: the points' distance (RMS path, pixels) along and across the shell.
        ridge: the mean's damping, path units squared (default ``SHELL_RIDGE`` times the
            path metric's largest eigenvalue).

    Returns:
        The states (M, n): each radius's points, one radius after another.
    """
    Ne, n = O.shape
    cs = O.mean(axis=0)
    if ridge is None:
        ridge = SHELL_RIDGE / MEAN_RIDGE_FRACTION * mean_ridge(O)
    xm = cs * (mean - c.mean()) / (cs @ cs + ridge)
    N = np.linalg.svd(cs[None, :])[2][1:].T if cs @ cs > 0 else np.eye(n)  # (n, n - 1)
    Oc = O - cs
    A = Oc @ N / np.sqrt(Ne)
    b = (Oc @ xm + c - c.mean()) / np.sqrt(Ne)
    U, sv, Wt = np.linalg.svd(A, full_matrices=False)
    seen = sv > SHELL_RANK * (sv[0] if sv.size else 0.0)
    U, sv, Wt = U[:, seen], sv[seen], Wt[seen]
    zs = -Wt.T @ ((U.T @ b) / sv)
    v0 = float(np.sum((A @ zs + b) ** 2))
    std = np.sqrt(max(var, 0.0))
    count = int(np.clip(np.ceil((SHELL_HIGH - SHELL_LOW) * std / spacing) + 1, 3, SHELL_MAX_RADII))
    X = []
    for f in np.linspace(SHELL_LOW, SHELL_HIGH, count):
        r = np.sqrt(max(f * f * var - v0, 0.0))
        u = shell_directions(int(seen.sum()), int(np.clip(np.ceil(2.0 * np.pi * r / spacing), SHELL_DIRECTIONS,
                                                          SHELL_MAX_DIRECTIONS)))
        X.append(xm + (zs + (u * (r / sv)) @ Wt) @ N.T)
    return np.concatenate(X)


def descend(X: np.ndarray, score, moves: np.ndarray, scales, rounds: int = SHELL_ROUNDS):
    """Each of the states ``X`` (M, n) moved downhill on ``score`` (a vectorized function of
    states (K, n) to (K,)): at each scale in ``scales`` ``rounds`` times, every state tries
    ``X + scale moves[k]`` for each fixed move (m, n) and keeps the best if it is lower.

    Returns:
        ``(X, scores)``: the moved states and their scores (the input is not changed).
    """
    X = np.array(X, dtype=float)
    value = score(X)
    M, n = X.shape
    m = len(moves)
    for scale in scales:
        for _ in range(rounds):
            trial = (X[:, None, :] + scale * moves[None]).reshape(M * m, n)
            tv = score(trial).reshape(M, m)
            k = np.argmin(tv, axis=1)
            best = tv[np.arange(M), k]
            better = best < value
            X[better] = trial.reshape(M, m, n)[better, k[better]]
            value[better] = best[better]
    return X, value


def path_moves(O: np.ndarray, count: int = SHELL_MOVES, seed: int = DESIGN_SEED) -> np.ndarray:
    """Fixed state moves (count, n) of unit RMS path: ``dx = R^-T u`` with ``R R^T`` the
    path metric ``O^T O / Ne`` (ridged as :func:`path_design`'s) and ``u`` fixed unit
    directions (a state column ``O`` does not see moves not at all)."""
    n = O.shape[1]
    seen = np.flatnonzero(np.any(O != 0.0, axis=0))
    gram = O[:, seen].T @ O[:, seen] / len(O)
    R = np.linalg.cholesky(gram + DESIGN_JITTER * np.trace(gram) * np.eye(len(seen)))
    u = np.random.default_rng(seed).normal(size=(count, len(seen)))  # a fixed design
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    moves = np.zeros((count, n))
    moves[:, seen] = np.linalg.solve(R.T, u.T).T
    return moves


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
        self._KP: dict[bool, np.ndarray] = {}  # the scores' kernels, with and without the smoother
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

    def _histogram(self, positions: np.ndarray, linear: bool = False) -> np.ndarray:
        """Steps per bin (M, nbins + 2), the first and last columns off the sensor; ``linear``:
        each step shared between the two bins whose centres it lies between, in proportion
        to its nearness (cloud in cell: the blurred profile of a step between two centres is
        interpolated, an error second order in the bin width, not first: a path's score no
        longer jumps as its steps cross bin edges)."""
        M, Ne = positions.shape
        nb2 = self.nbins + 2
        # positions beyond the sensor clipped to a bin's width or two off it: the edge columns
        u = (np.clip(positions, -2.0 * self.width, self.size + self.width) - self._edges0) / self.width
        rows = (np.arange(M) * nb2)[:, None]
        if not linear:
            b = np.clip(np.floor(u).astype(np.int64) + 1, 0, nb2 - 1) + rows
            return np.bincount(b.ravel(), minlength=M * nb2).reshape(M, nb2).astype(float)
        u = u - 0.5  # in bin centres: bin k's centre at k
        lo = np.floor(u)
        w = u - lo
        lo = lo.astype(np.int64) + 1
        H = np.bincount((np.clip(lo, 0, nb2 - 1) + rows).ravel(), (1.0 - w).ravel(), minlength=M * nb2)
        H += np.bincount((np.clip(lo + 1, 0, nb2 - 1) + rows).ravel(), w.ravel(), minlength=M * nb2)
        return H.reshape(M, nb2)

    def predict(self, positions: np.ndarray) -> np.ndarray:
        """Binned profiles (M, nbins) of paths ``positions`` (M, Ne) in pixel coordinates."""
        return self._histogram(positions)[:, 1:-1] @ self.K

    def scores(self, positions: np.ndarray, measured_bins: np.ndarray, smooth: bool = True,
               linear: bool = False) -> np.ndarray:
        """Sum of squared binned residuals of each path (lower is better); ``smooth`` False:
        the residual as it is, nothing put down to a smooth background (a clean frame's:
        a long streak's slowly varying light is what a smooth background would explain);
        ``linear``: the steps shared between bins (:meth:`_histogram`)."""
        keep = self.keep if smooth else None
        KP = self._KP.get(keep is None)
        if KP is None:
            KP = self.K if keep is None else self.K @ keep.T
            KP = self._KP[keep is None] = np.vstack([np.zeros(self.nbins), KP, np.zeros(self.nbins)])  # off-sensor rows
        t = measured_bins if keep is None else keep @ measured_bins
        r = self._histogram(positions, linear) @ KP - t[None, :]
        return np.einsum("mb,mb->m", r, r)


def distinct(paths: np.ndarray, order: np.ndarray, separation: float, count: int) -> list[int]:
    """The first ``count`` indices in ``order`` whose paths (M, Ne) are more than
    ``separation`` apart (RMS) from every one picked before (greedy, one vector pass a pick
    over the paths not yet within the separation of a pick). ``paths`` may be any
    coordinates whose RMS distance is the paths' (:func:`path_coordinates`: a few per path,
    not ``Ne``)."""
    top = np.asarray(order[: max(DISTINCT_POOL * count, DISTINCT_POOL_MIN)])
    cand = paths[top]
    picked: list[int] = []
    # the pool's positions still apart from every pick, in order: a path once within the
    # separation of a pick never is apart again, so only these are measured from the next
    eligible = np.arange(len(top))
    sep2 = separation * separation * cand.shape[1]  # RMS > separation, as a sum of squares
    while len(picked) < count and eligible.size:
        k = int(eligible[0])
        picked.append(int(top[k]))
        rest = eligible[1:]
        d = cand[rest] - cand[k]
        eligible = rest[np.einsum("ij,ij->i", d, d) > sep2]  # NaN: never apart
    return picked


class CandidateSearch:
    """The cold start's candidate states of one IBE model (steps 1-3 of the module docstring):
    the fixed designs and binned profile models, made once at the estimator's construction.

    Args:
        lifted: the lifted plant (the exposed outputs of a state).
        camera: the estimator's camera (its kernel, noise and shape).
        families: the state indices (per axis block, of ``lifted.n``) a candidate may move,
            per family of candidates (the first: every free state; a second with a
            disturbance model: the mirror's state alone).
        background: the unknown background's basis, or None (scores remove what its smooth
            fit could explain).
        settings: the start-up's constants.
        noise_std: the noise sigma at the background level (the lit regions' floor).
    """

    def __init__(self, lifted, camera, families: list[np.ndarray], background, settings, noise_std: float):
        self.lifted, self.camera, self.settings = lifted, camera, settings
        self.axes, self.nx = lifted.axes, lifted.nx
        self.families = families
        self.noise_std = noise_std
        n = lifted.n
        self.ridge: list[list[float]] = [[] for _ in families]
        self.design: list[list[np.ndarray]] = [[] for _ in families]
        for f, free in enumerate(families):
            for a in range(self.axes):
                O = lifted.O[a][:, a * n : (a + 1) * n][:, free]
                self.ridge[f].append(mean_ridge(O))
                design = np.zeros((settings.candidates, n))
                design[:, free] = path_design(O, settings.candidates)
                self.design[f].append(design)
        # the kernel's variance along each axis as the camera samples it (integrated pixels
        # add the unit box's 1/12); a row sensor sees the PSF's cut along its row, not its
        # marginal (a non-separable PSF's differ; a diagonal Gaussian's are one, bit for bit)
        moment = kernel_moment_function(camera.kernel, camera.mode, "center", row=0.0 if camera.shape[0] == 1 else None)
        self._kernel_var = [moment(*((2, 0) if a == 0 else (0, 2))) for a in range(self.axes)]
        one = camera.expected(np.zeros((1, self.axes)), lifted.timing.tf) - camera.baseline
        light = float(np.sum(one))  # one step's light at rest
        basis = [None, None] if background is None else [background.Bx, background.By]
        self.binned = [
            BinnedProfile(camera.shape[1 - a], settings.bin_sigmas * camera.kernel.std[a], camera.kernel.std[a],
                          light, background=basis[a])
            for a in range(self.axes)
        ]

    def families_of(self, S: np.ndarray, raw: np.ndarray, us, smooth: bool = True,
                    shell: bool = False) -> list[list[np.ndarray]]:
        """Whole-state candidates per family, best first (:meth:`joint` of each axis's).

        Args:
            S: the frame's light less the background guess (H, W): its lit regions seed.
            raw: the frame's light (H, W): what candidates are scored against.
            us: the frame period's inputs (N, axes).
            smooth: score after removing what a smooth background explains (False: the
                residual as it is, :meth:`BinnedProfile.scores`).
            shell: the moment shell's candidates (:meth:`axis_candidates`).
        """
        H, W = S.shape
        # the marginal profile along each axis is the 1-D streak of that axis's path; the lit
        # regions come from it less the background guess, the scores from it as it is
        profiles = [((S.sum(axis=0), H) if a == 0 else (S.sum(axis=1), W),
                     raw.sum(axis=0) if a == 0 else raw.sum(axis=1)) for a in range(self.axes)]
        families = []
        for f in range(len(self.families)):
            per_axis = [self.axis_candidates(a, prof, summed, us, measured, family=f, smooth=smooth, shell=shell)
                        for a, ((prof, summed), measured) in enumerate(profiles)]
            families.append(self.joint(per_axis, SHELL_JOINT if shell else None))
        return families

    def joint(self, per_axis: list[list[np.ndarray]], top: int | None = None) -> list[np.ndarray]:
        """Whole-state candidates from each axis's: one axis's as they are; two axes' combined
        (the best ``top`` of each, default ``joint_per_axis``)."""
        if self.axes == 1:
            return list(per_axis[0])
        n = self.lifted.n
        top = self.settings.joint_per_axis if top is None else top
        joint = []
        for ca in per_axis[0][:top]:
            for cb in per_axis[1][:top]:
                x = ca.copy()
                x[n:] = cb[n:]
                joint.append(x)
        return joint

    def reversed(self, x: np.ndarray, us) -> np.ndarray:
        """The state whose exposed path best runs that of ``x`` backwards (least squares)."""
        L = self.lifted
        y = L.exposure_outputs(x, us)[::-1] - L.input_outputs(us)  # (Ne, axes)
        out = np.zeros(self.nx)
        for a in range(self.axes):
            sl = slice(a * L.n, (a + 1) * L.n)
            out[sl] = np.linalg.lstsq(L.O[a][:, sl], y[:, a], rcond=None)[0]
        return out

    def rank_by_frame(self, joint, Y, us, background_image, valid, variance) -> list[np.ndarray]:
        """Candidates ordered by their frame residual (one render for all of them).

        Args:
            joint: the candidates.
            Y: the frame; valid: its pixels in the cost.
            us: the frame period's inputs.
            background_image: the unknown background's guess (H, W), or None.
            variance: the pixel variance at a prediction (a function).
        """
        X = np.stack(joint)
        y = self.lifted.exposure_outputs(X, us)  # (C, Ne, axes)
        pred = self.camera.expected(y, self.lifted.timing.tf)
        if background_image is not None:
            pred = pred + background_image
        r = np.where(valid, Y - pred, 0.0)
        w = 1.0 / variance(pred)
        score = 0.5 * np.sum(w * r * r, axis=(-2, -1))
        return [joint[i] for i in np.argsort(score)]

    def _regions(self, profile: np.ndarray, summed: int, sigma_k: float) -> list[tuple[int, int]]:
        """The lit regions of a profile at rising thresholds: light the background guess
        missed merges with the streak at a low one; the streak's bright turning points
        stand alone at a high one."""
        s = self.settings
        floor = s.floor_sigmas * self.noise_std * np.sqrt(summed)
        regions: list[tuple[int, int]] = []
        for level in s.levels:
            threshold = max(floor, level * float(profile.max()))
            for r in bright_regions(profile, threshold, gap=s.region_gap * sigma_k):
                if r not in regions and len(regions) < s.regions:
                    regions.append(r)
        return regions

    def _seeds(self, a: int, profile: np.ndarray, summed: int, shell: bool) -> list[tuple[float, float, float]]:
        """The candidates' seeds ``(mean, var, spread)`` of axis ``a``'s profile: each lit
        region's light's mean path and variance, and the spread its candidates take about the
        mean; in case other light biases that mean, means spread across the region too (the
        design's seeds), or (``shell``) the whole lit extent's moments first: a path that
        rings through the exposure lights its turning points brightest, each a region of its
        own, while its mean and spread are the whole streak's."""
        s = self.settings
        eta0 = float(self.camera.kernel.center[a])
        sigma_k = float(self.camera.kernel.std[a])
        var_k = self._kernel_var[a]  # the kernel's variance along the axis, as sampled
        regions = self._regions(profile, summed, sigma_k)
        whole = (min(lo for lo, _ in regions), max(hi for _, hi in regions))
        if shell and whole not in regions:
            regions = [whole] + regions
        seeds = []
        margin = s.region_margin * sigma_k
        for lo, hi in regions:
            mean, var = region_moments(profile, lo - margin, hi + margin, eta0, var_k)
            spread = np.sqrt(var + mean**2) + s.spread_pad * sigma_k
            seeds.append((mean, var, spread))
            if not shell:
                seeds += [(float(m), var, spread) for m in np.linspace(lo, hi, s.means) - eta0]
        return seeds

    def axis_candidates(self, a: int, profile: np.ndarray, summed: int, us, measured=None,
                        family: int = 0, smooth: bool = True, shell: bool = False) -> list[np.ndarray]:
        """States of axis ``a`` whose exposure path could have made the profile, best first.

        ``profile`` is the frame (background guess removed) summed over ``summed`` pixels
        across the axis, ``measured`` the same without the guess (what candidates are scored
        against); candidates from each lit region, over the free states of ``family``;
        ``smooth``: see :meth:`BinnedProfile.scores`; ``shell``: the moment shell's
        candidates (:func:`moment_shell`) instead of the mean-matched design's.
        """
        s = self.settings
        L = self.lifted
        n = L.n
        sl = slice(a * n, (a + 1) * n)
        O = L.O[a][:, sl].copy()  # (Ne, n)
        O[:, np.setdiff1d(np.arange(n), self.families[family])] = 0.0  # held: zero in every candidate
        c = L.input_outputs(us)[:, a]  # the inputs' part of the path
        eta0 = float(self.camera.kernel.center[a])
        sigma_k = float(self.camera.kernel.std[a])
        seeds = self._seeds(a, profile, summed, shell)
        design = self.design[family][a]
        ridge = self.ridge[family][a]
        if shell:
            X = np.concatenate([moment_shell(O, c, m, v, SHELL_SPACING * sigma_k) for m, v, _ in seeds])
        else:  # each seed's share of the design, all seeds' clouds at once
            per = max(len(design) // len(seeds), 1)
            blocks = [design[k * per % len(design):][:per] for k in range(len(seeds))]
            sizes = [len(b) for b in blocks]
            X = mean_matched_states(O, c, np.repeat([m for m, _, _ in seeds], sizes),
                                    np.repeat([sp for _, _, sp in seeds], sizes), np.concatenate(blocks), ridge)
        binned = self.binned[a]
        target = binned.bin(profile if measured is None else measured)
        T = path_coordinates(O)  # distinct paths told apart in the path's own few coordinates
        score = binned.scores(X @ O.T + c + eta0, target, smooth, linear=shell)
        if shell:  # its best distinct points settled in their basins of the score, then picked
            seeds = distinct(X @ T, np.argsort(score), sigma_k, SHELL_SEEDS)
            X, score = descend(X[seeds], lambda Z: binned.scores(Z @ O.T + c + eta0, target, smooth, linear=True),
                               path_moves(O), [f * sigma_k for f in SHELL_SCALES])
            picked = distinct(X @ T, np.argsort(score), SHELL_PICK_SEPARATION * sigma_k, SHELL_KEPT)
            return [self._whole(a, X[i]) for i in picked]
        # finer searches around the best few: the design's cloud shrunk about each of them
        for frac in s.refine_scales:
            best = distinct(X @ T, np.argsort(score), s.seed_separation * sigma_k, s.refine_seeds)
            scale = frac * max(sp for _, _, sp in seeds)
            per = max(len(design) // (s.refine_split * max(len(best), 1)), 1)
            local = np.concatenate([X[i] + design[k * per % len(design):][:per] * scale for k, i in enumerate(best)])
            X = np.concatenate([X, local])
            score = np.concatenate([score, binned.scores(local @ O.T + c + eta0, target, smooth)])
        picked = distinct(X @ T, np.argsort(score), s.pick_separation * sigma_k, s.per_axis)
        return [self._whole(a, X[i]) for i in picked]

    def _whole(self, a: int, xa: np.ndarray) -> np.ndarray:
        """The whole state (nx,) with axis ``a``'s block ``xa`` and zero elsewhere."""
        x = np.zeros(self.nx)
        x[a * self.lifted.n : (a + 1) * self.lifted.n] = xa
        return x


def fast_projector(As: np.ndarray, threshold: float = FAST_MODE) -> np.ndarray | None:
    """The oblique projector ``E`` onto the modes of the frame-to-frame map ``As`` that a
    frame forgets (eigenvalues below ``threshold`` in magnitude), along the others.

    With ``As = V diag(mu) V^-1`` and ``F`` the fast modes' columns::

        E = V[:, F] (V^-1)[F, :]        (E^2 = E, As E = E As)

    (a complex pair is fast or slow together, so ``E`` is real).

    Args:
        As: (nx, nx) the lifted plant's state map over one frame period.
        threshold: the largest eigenvalue magnitude of a fast mode.

    Returns:
        ``E`` (nx, nx), or None where no mode is fast (or ``As`` has no eigenbasis to
        split it by: a defective map).
    """
    mu, V = np.linalg.eig(As)
    fast = np.abs(mu) < threshold
    if not fast.any():
        return None
    if np.linalg.cond(V) > 1e8:  # a defective map: no modal split to trust
        return None
    E = V[:, fast] @ np.linalg.inv(V)[fast, :]
    return np.real(E)


def prior_kept(theta: np.ndarray, c: np.ndarray, hessian: np.ndarray, zbar: np.ndarray, info: np.ndarray,
               E: np.ndarray, weak: float = WEAK_INFORMATION):
    """A fit whose fast modes the frame hardly informs, those modes kept at the prior
    (Schmidt's consider update of them; the other unknowns' estimate is the fit's).

    With ``z = [x, c]``, the fit's posterior ``(z_hat, P = H^-1)``, the prior
    ``(zbar, P0 = Lambda^-1)`` and ``E`` the projector onto the fast modes (in ``z``: zero
    on ``c``), the frame's information on the fast modes relative to the prior's is the
    generalized eigenvalues ``lambda`` of ``(E P0 E^T, E P E^T)``: ``1 + lambda`` is the
    variance ratio prior / posterior per fast direction. Where every one is below ``weak``::

        z' = z_hat - E (z_hat - zbar),     P' = P - E P E^T + E P0 E^T

    (the consider filter: the gain rows of the fast modes zeroed; the other rows, and so the
    other unknowns' estimate, are the full update's; ``P' >= P``).

    Args:
        theta: the fit's state.
        c: the fit's secondary unknowns.
        hessian: the fit's Hessian over ``[theta, c]`` (the posterior information).
        zbar: the prior's mean over ``[x, c]``.
        info: the prior's information over ``[x, c]``.
        E: the state's fast projector (nx, nx), :func:`fast_projector`.
        weak: the information ratio below which a fast mode is kept at its prior.

    Returns:
        ``(theta, c, hessian, kept)``: unchanged with ``kept`` False where the prior does not
        constrain the state (no information), the frame informs a fast mode at least
        ``weak`` of its prior, or a matrix is not invertible.
    """
    nx = len(theta)
    if hessian is None or info is None or zbar is None:
        return theta, c, hessian, False
    with np.errstate(all="ignore"):
        try:
            P = np.linalg.inv(hessian)
            P0 = np.linalg.inv(info)[:nx, :nx]
        except np.linalg.LinAlgError:
            return theta, c, hessian, False
    if not (np.isfinite(P).all() and np.isfinite(P0).all()):
        return theta, c, hessian, False
    # the fast subspace's prior and posterior covariances, in a basis of it
    basis = np.linalg.svd(E)[0][:, : int(round(np.trace(E)))]  # (nx, f) spans E's range
    Lf = np.linalg.pinv(E @ basis) @ E  # coordinates of E x in the basis: E x = (E basis) Lf x
    prior_f = Lf @ P0 @ Lf.T
    post_f = Lf @ P[:nx, :nx] @ Lf.T
    try:
        ratio = np.linalg.eigvals(np.linalg.solve(post_f, prior_f)).real  # 1 + lambda
    except np.linalg.LinAlgError:
        return theta, c, hessian, False
    if not np.all(ratio - 1.0 < weak):
        return theta, c, hessian, False
    Ez = np.zeros_like(P)
    Ez[:nx, :nx] = E
    z = np.concatenate([theta, c]) - Ez[:, :nx] @ (theta - zbar[:nx])
    P1 = P - Ez @ P @ Ez.T
    P1[:nx, :nx] += E @ P0 @ E.T
    P1 = 0.5 * (P1 + P1.T)
    with np.errstate(all="ignore"):
        try:
            H1 = np.linalg.inv(P1)
        except np.linalg.LinAlgError:
            return theta, c, hessian, False
    if not np.isfinite(H1).all():
        return theta, c, hessian, False
    return z[:nx], z[nx:], 0.5 * (H1 + H1.T), True
