"""The IBE's one Gauss-Newton solver, for one fit and for a batch of them (Sec. IX-A).

:class:`GaussNewton` minimizes the MAP cost of :mod:`estimators.ibe.problem` for B fits at
once (B = 1: a single fit, on a :class:`~estimators.ibe.problem.WindowProblem`; a batch, on
a :class:`~estimators.ibe.problem.BatchProblem`): one body of code makes every decision, env
by env, and the problem does the arithmetic for the envs at hand at once. Each iteration
solves the normal equations
``(J^T W J + Lambda) d = J^T W r - Lambda (z - zbar)`` at the current linearization, the state
alone while far from the minimum (the background would soak up the misfit), and measures the
step in standard deviations of the estimate, ``m = sqrt(d^T H d)``. A fit stops when

- ``m <= stat_tol``: the step is below the noise; it is taken and the solve ends;
- ``m <= trusted``, or ``m <= near`` with a path move of at most ``trusted_shift`` spot
  widths (joint steps only): the streak is linear in the state to ``(shift / width)^2``
  there, so the step is taken as it is (its cost not checked; the cost reported is that
  before it);
- the line search (backtracking from the whole step, or from ``turn_back_alpha`` of a step
  that turns back on the last one) finds no lower cost along ``d``: a minimum;
- the accepted step is below ``xtol`` relative, the cost falls by less than ``ftol``
  relative or than the noise can tell (``stat_tol^2 / 2``), or the cost is zero;
- near the minimum (a trial without its Jacobian), a chord step, the old Jacobian with the
  trial's residual, is below ``stat_tol``;
- after ``max_iter`` iterations (not converged).

Under Huber's loss a converged fit is searched once for gross outliers (beyond
``huber_reject`` thresholds; when they are at most ``huber_reject_max`` of the pixels they
are dropped) and polished by a second descent. ``coarse``: stop as soon as a step is within
``near`` standard deviations (enough for the start-up to rank and seed from), or within a
radius of its own. The numbers
are a :class:`~estimators.ibe.settings.GaussNewtonSettings`.

A :class:`SolveRequest` is what an IBE's update asks for (the batching protocol of
:func:`estimators.core.batch.update_many`): its ``solve()`` is the single fit, and requests
of one model, window length and kind run as one batch through :meth:`SolveRequest.solve_many`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .problem import BatchProblem, Entry, MapModel, WindowProblem
from .settings import GaussNewtonSettings

__all__ = ["Fit", "GaussNewton", "SolveRequest"]


@dataclass
class Fit:
    """One Gauss-Newton solve over a window: its minimizer, Hessian and costs.

    Attributes:
        theta: the state at the window's first frame start (nx,).
        c: the background's coefficients (nb,).
        hessian: the Gauss-Newton Hessian (data + prior) over ``z = [theta, c]`` at the
            solution's linearization (nz, nz): the inverse of the Laplace covariance.
        data_cost: the data term of the cost; cost: data + prior.
        expected: what the data cost is at the truth on average (half a unit per pixel).
        iterations: Gauss-Newton iterations (both descents under Huber's polish).
        converged: whether a stopping rule other than ``max_iter`` ended it.
        last_path: the exposed outputs (Ne, axes) of the window's newest frame.
        outliers: gross outlier pixels left out (Huber's loss).
        start: ``(theta0, c0, pred0)``: where a single fit started and its prediction there
            (K, H, W), the first linearization's render (read only: a caller that needs the
            frame at the start, e.g. the light test at the prior mean, renders it no more);
            None for a batch's fits (a row of the batch's renders would keep all of them
            alive as long as one fit is kept).
    """

    theta: np.ndarray
    c: np.ndarray
    hessian: np.ndarray | None
    data_cost: float
    cost: float
    expected: float
    iterations: int
    converged: bool
    last_path: np.ndarray
    outliers: int = 0
    start: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


def _rows(x, idx: list[int]):
    """``x[idx]`` for the sorted distinct rows ``idx``: ``x`` itself when they are all of
    them (no copy of the large arrays a single fit holds)."""
    return x if len(idx) == len(x) else x[idx]


def _put(x, idx: list[int], value):
    """``x[idx] = value`` for the sorted distinct rows ``idx``, returning the array to keep:
    ``value`` itself when the rows are all of them (or ``x`` is not made yet)."""
    if x is None or len(idx) == len(x):
        return value
    x[idx] = value
    return x


def _add(x: np.ndarray, idx: list[int], value) -> None:
    """``x[idx] += value`` for the sorted distinct rows ``idx``."""
    if len(idx) == len(x):
        x += value
    else:
        x[idx] += value


def _norms(x: np.ndarray) -> list[float]:
    """The Euclidean norms of the rows of ``x`` (n, k): short rows of a few envs, summed in
    Python (cheaper than an array's reduction at these sizes)."""
    return [math.sqrt(sum(v * v for v in row)) for row in x.tolist()]


def _where(flags) -> list[int]:
    """The positions of the true flags."""
    return [i for i, f in enumerate(flags) if f]


class _Trials:
    """The line search's accepted trial points, one row per env searched (filled where
    found; the pieces stored whole when they are every env's at once)."""

    def __init__(self, n: int):
        self.n = n
        self.pieces: dict[str, np.ndarray] = {}
        self.has_j = [False] * n

    def put(self, rows: list[int], pieces: dict) -> None:
        """Keep ``pieces`` (name: an array of ``len(rows)`` rows) of the trials at ``rows``."""
        if not self.pieces and len(rows) == self.n:  # the usual case: every env at once
            self.pieces = pieces
            return
        for name, value in pieces.items():
            stored = self.pieces.get(name)
            if stored is None:
                stored = self.pieces[name] = np.empty((self.n,) + np.shape(value)[1:], dtype=np.asarray(value).dtype)
            stored[rows] = value


class GaussNewton:
    """Gauss-Newton with a backtracking line search on a MAP problem of B fits (the module
    docstring's rules, in :class:`~estimators.ibe.settings.GaussNewtonSettings`' numbers).

    The iterates ``z = [theta, c]`` (B, nz) and their linearizations (residual, prediction,
    Jacobian and weights where J was taken: the iterate's own, but for the step that ends a
    solve, taken unchecked; the covariance and the outlier test use the linearization) are
    arrays with a leading env axis, and the arithmetic on them is the problem's
    (:mod:`estimators.ibe.problem`), for the envs at hand at once. The decisions are made
    env by env, once for all problems: the envs still descending (``e``: their indices,
    sorted) and each rule's verdict are lists, the numbers they compare Python floats (a
    few envs: cheaper than arrays of them, and the same comparisons).

    Args:
        problem: a :class:`~estimators.ibe.problem.WindowProblem` (B = 1) or
            :class:`~estimators.ibe.problem.BatchProblem`.
        settings: the tolerances and step rules.
        coarse: stop as soon as a step is within ``settings.near`` standard deviations (a
            number: within that many, instead; False: descend to the end).
    """

    def __init__(self, problem, settings: GaussNewtonSettings, *, coarse: bool | float = False):
        self.p, self.s, self.coarse = problem, settings, bool(coarse)
        self.shift_ok = settings.trusted_shift * problem.spot_width
        # the squared step lengths of the rules: below the noise, trusted, near (a coarse
        # solve's own radius, where it is given one: the solve stops there)
        near = settings.near if isinstance(coarse, bool) else float(coarse)
        self._stat2, self._trusted2, self._near2 = settings.stat_tol**2, settings.trusted**2, near**2
        B, nz = problem.size, problem.nx + problem.nb
        self.tracked = [bool(t) for t in problem.tracked]  # a prior on the state: the joint system at once
        self.joint = [False] * B  # the env steps jointly (state and background)
        self.has_prev = [False] * B
        self.iterations = [0] * B
        self.prev = np.zeros((B, nz))  # the last line-searched steps
        self.hessian = np.zeros((B, nz, nz))  # the last joint systems
        self.r = self.pred = self.J = self.wb = self.w = None
        self.dcost = self.cost = None

    def run(self, theta0, c0) -> list[Fit]:
        """Descend every fit from ``theta0`` (B, nx) and ``c0`` (B, nb; ignored without a
        background); under Huber's loss reject gross outliers once and polish.

        Returns:
            The B fits: minimizer, joint Gauss-Newton Hessian, costs and iterations.

        Raises:
            LinAlgError: a batch's singular system (a single fit falls back to least squares).
        """
        p = self.p
        B = p.size
        every = list(range(B))
        self.theta = np.array(theta0, dtype=float).reshape(B, p.nx)
        self.c = np.zeros((B, 0)) if p.nb == 0 else np.array(c0, dtype=float).reshape(B, p.nb)
        theta0, c0 = self.theta.copy(), self.c.copy()  # the iterates move in place
        self._start_pred = None
        converged = self._descend(every)
        outliers = [0] * B
        if p.loss == "huber":
            dropped = self._reject_outliers([b for b in every if converged[b]])
            if dropped:  # the polish once gross outliers are dropped
                polish = sorted(dropped)
                for b, ok in zip(polish, self._descend(polish)):
                    converged[b], outliers[b] = ok, dropped[b]
        expected, dcost, cost = p.expected(every).tolist(), self.dcost.tolist(), self.cost.tolist()
        # each fit's arrays are rows of the solver's (views: nothing writes them any more)
        return [Fit(theta=self.theta[b], c=self.c[b], hessian=self.hessian[b],
                    data_cost=dcost[b], cost=cost[b], expected=expected[b], iterations=self.iterations[b],
                    converged=converged[b], last_path=p.last_path(b, self.theta[b]), outliers=outliers[b],
                    start=None if B > 1 else (theta0[b], c0[b], self._start_pred[b]))
                for b in every]

    # the descent ---------------------------------------------------------------------------
    def _descend(self, envs: list[int]) -> list[bool]:
        """One Gauss-Newton descent of ``envs`` from their iterates (the stopping rules in
        the module docstring); leaves their joint Hessian. Returns whether each converged."""
        self._linearize(envs)
        if self._start_pred is None:  # the start's render (a single fit's: its array is not written again)
            self._start_pred = self.pred
        for b in envs:  # far from the minimum the state moves alone (a prior can be far off)
            self.joint[b] = self.has_prev[b] = False
        e = envs
        for _ in range(self.s.max_iter):
            for b in e:
                self.iterations[b] += 1
            e = [b for b, ended in zip(e, self._iteration(e)) if not ended]
            if not e:
                break
        self._joint_hessian(envs)
        left = set(e)  # still descending after max_iter
        return [b not in left for b in envs]

    def _iteration(self, e: list[int]) -> list[bool]:
        """One Gauss-Newton iteration of the envs ``e``: whether each solve ends."""
        step, m2, near, H = self._direction(e)
        as_is = self._as_is(e, step, m2)
        if self.coarse:  # near the minimum: enough to rank and seed from
            as_is = [a and not n for a, n in zip(as_is, near)]
        moved = _where(as_is)
        if moved:
            self._move(e, moved, step)
        ended = [a or n for a, n in zip(as_is, near)] if self.coarse else as_is
        search = [i for i, x in enumerate(ended) if not x]
        if not search:
            return ended
        es, step, m2 = [e[i] for i in search], _rows(step, search), [m2[i] for i in search]
        alpha = self._first_alpha(es, step, _rows(H, search))
        found, trials = self._line_search(es, step, m2, alpha)
        # no descent along the direction: a minimum
        done = self._accept(es, found, step, trials) if any(found) else [True] * len(es)
        for i, d in zip(search, done):
            ended[i] = d
        return ended

    def _linearize(self, envs: list[int]) -> None:
        """Residual, Jacobian, weights and costs at the iterates of ``envs``."""
        p = self.p
        theta, c = _rows(self.theta, envs), _rows(self.c, envs)
        r, pred, J = p.evaluate(envs, theta, c, True)
        wb = p.base_weights(envs, pred)
        self._relinearized(envs, r, pred, J, wb)
        dcost = p.data_cost(r, wb)
        self.dcost = _put(self.dcost, envs, dcost)
        self.cost = _put(self.cost, envs, dcost + p.prior_cost(envs, theta, c))

    def _relinearized(self, envs: list[int], r, pred, J, wb) -> None:
        """The linearization of ``envs`` moves to ``(r, pred, J, wb)`` (and its IRLS weights)."""
        self.r = _put(self.r, envs, r)
        self.pred = _put(self.pred, envs, pred)
        self.J = _put(self.J, envs, J)
        self.wb = _put(self.wb, envs, wb)
        self.w = _put(self.w, envs, self.p.irls_weights(r, wb))

    def _system(self, e: list[int], joint: bool, r=None, w=None):
        """The normal equations of ``e`` at their linearization (or the residual ``r`` with
        weights ``w`` and the linearization's Jacobian)."""
        r = _rows(self.r, e) if r is None else r
        w = _rows(self.w, e) if w is None else w
        return self.p.normal_equations(e, r, w, _rows(self.J, e), _rows(self.theta, e), _rows(self.c, e), joint)

    def _direction(self, e: list[int]):
        """The Gauss-Newton steps at the linearization: ``(step, m^2, near, H)``.

        Until an env steps jointly, the state's step first; once that step is within
        ``near`` standard deviations (``near``), the joint step (and jointly from then on;
        not in a coarse solve, which stops there).
        """
        p = self.p
        nz = p.nx + p.nb
        # without a background the state's step is the joint one
        je = [self.joint[b] for b in e] if p.nb else [True] * len(e)
        H, g = self._system(e, p.joint_first(je))
        step, m2a = p.steps(H, g, je)
        m2 = m2a.tolist()
        near = [x <= self._near2 for x in m2]
        if p.nb and not self.coarse:
            now = [i for i, (n, j) in enumerate(zip(near, je)) if n and not j]
            if now:
                if H.shape[-1] != nz:
                    H, g = self._system(e, True)
                if len(now) == len(e):
                    step, m2a = p.step(H, g, nz)
                else:
                    step[now], m2a[now] = p.step(H[now], g[now], nz)
                m2 = m2a.tolist()
                for i in now:
                    je[i] = True
        for b, j in zip(e, je):
            self.joint[b] = j
        if H.shape[-1] == nz:  # a state's system alone is made joint at the end (_joint_hessian)
            self.hessian = _put(self.hessian, e, H)
        return step, m2, near, H

    def _as_is(self, e: list[int], step, m2: list[float]) -> list[bool]:
        """Whether each step is taken without a line search, ending the solve: below
        ``stat_tol`` standard deviations, or (joint) within ``trusted``, or within ``near``
        moving the path by at most ``trusted_shift`` spot widths."""
        as_is, short = [], []
        for i, (b, x) in enumerate(zip(e, m2)):
            if x <= self._stat2:
                as_is.append(True)
            elif not self.joint[b] or x > self._near2:
                as_is.append(False)
            else:  # joint, within near: trusted, or moving the path little
                as_is.append(x <= self._trusted2)
                if x > self._trusted2:
                    short.append(i)
        if short:
            shifts = self.p.path_shift([e[i] for i in short], _rows(step, short)).tolist()
            for i, shift in zip(short, shifts):
                as_is[i] = shift <= self.shift_ok
        return as_is

    def _move(self, e: list[int], rows: list[int], step) -> None:
        """Take the steps of the envs ``e[rows]`` whole (the linearization stays where it was)."""
        nx = self.p.nx
        envs, step = (e, step) if len(rows) == len(e) else ([e[i] for i in rows], step[rows])
        _add(self.theta, envs, step[:, :nx])
        _add(self.c, envs, step[:, nx:])

    def _first_alpha(self, e: list[int], step, H) -> list[float]:
        """The line search's first step lengths: 1, or ``turn_back_alpha`` for a step that
        turns back on the last one (a curved valley: cosine in the Hessian's metric below
        ``-turn_back_cos``); the steps become the last ones."""
        alpha = [1.0] * len(e)
        again = [i for i, b in enumerate(e) if self.has_prev[b]]
        if again:
            k = H.shape[-1]  # the system's unknowns (the state's alone: the rest of a step is zero)
            s_, p_, Hk = _rows(step, again)[:, :k], self.prev[[e[i] for i in again]][:, :k], _rows(H, again)
            ss = np.einsum("bi,bij,bj->b", s_, Hk, s_).tolist()
            pp = np.einsum("bi,bij,bj->b", p_, Hk, p_).tolist()
            sp = np.einsum("bi,bij,bj->b", s_, Hk, p_).tolist()
            for i, a, b, c in zip(again, ss, pp, sp):
                norms = a * b  # < 0 only for a numerically indefinite H
                if norms >= 0.0 and c < -self.s.turn_back_cos * math.sqrt(norms):
                    alpha[i] = self.s.turn_back_alpha
        self.prev = _put(self.prev, e, step)
        for b in e:
            self.has_prev[b] = True
        return alpha

    def _line_search(self, e: list[int], step, m2: list[float], alpha: list[float]):
        """Backtracking in rounds over the envs still searching: ``z + alpha d`` for ``alpha``
        halved up to ``backtracks`` times until the cost does not rise. Returns ``found`` per
        env and the trials found (:class:`_Trials`: their pieces, ``has_j`` where the
        Jacobian was rendered: a long step, beyond ``near``, at ``alpha >= trial_jacobian``)."""
        p, s = self.p, self.s
        nx = p.nx
        theta, c, cost = _rows(self.theta, e), _rows(self.c, e), _rows(self.cost, e).tolist()
        found = [False] * len(e)
        trials = _Trials(len(e))
        long = [x > self._near2 for x in m2]
        left = list(range(len(e)))  # the rows still searching
        for _ in range(s.backtracks):
            a = np.array([alpha[i] for i in left])[:, None]
            sq = _rows(step, left)
            t_theta = _rows(theta, left) + a * sq[:, :nx]
            t_c = _rows(c, left) + a * sq[:, nx:]
            # a trial that overflows, or takes the spot beyond where it images to zero (a flat
            # cost, where "no rise" means nothing), is shortened
            ok = p.images([e[i] for i in left], t_theta, t_c).tolist()
            q = left
            if not all(ok):
                for i, o in zip(left, ok):
                    if not o:
                        alpha[i] *= 0.5
                keep = _where(ok)
                q, t_theta, t_c = [left[k] for k in keep], t_theta[keep], t_c[keep]
            # a long step taken whole or halved will most likely be kept: its Jacobian along
            want = [long[i] and alpha[i] >= s.trial_jacobian for i in q]
            got = 0
            for with_j in (True, False):
                sel = [k for k, w in enumerate(want) if w == with_j]
                if sel:
                    got += self._trial(e, [q[k] for k in sel], _rows(t_theta, sel), _rows(t_c, sel), with_j, cost,
                                       alpha, found, trials)
            if got == len(left):
                break
            if got:
                left = [i for i in left if not found[i]]
        return found, trials

    def _trial(self, e, q: list[int], theta, c, with_j: bool, cost: list[float], alpha: list[float],
               found: list[bool], trials: _Trials) -> int:
        """The cost at the trial points of searched envs ``q`` (rows of ``e``): kept where it
        does not rise, else their steps halved. Returns how many were kept."""
        p = self.p
        eq = [e[i] for i in q]
        r, pred, J = p.evaluate(eq, theta, c, with_j)
        wb = p.base_weights(eq, pred) if p.weighting == "camera" else _rows(self.wb, eq)
        dcost = p.data_cost(r, wb)
        tcost = dcost + p.prior_cost(eq, theta, c)
        good = [k for k, (t, i) in enumerate(zip(tcost.tolist(), q)) if t <= cost[i]]
        if good:
            pieces = dict(theta=theta, c=c, r=r, pred=pred, wb=wb, dcost=dcost, cost=tcost,
                          alpha=np.array([alpha[i] for i in q]))
            if with_j:
                pieces["J"] = J
            if len(good) < len(q):
                pieces = {k: v[good] for k, v in pieces.items()}
            kept = [q[k] for k in good]
            trials.put(kept, pieces)
            for i in kept:
                found[i], trials.has_j[i] = True, with_j
        if len(good) < len(q):
            for k in set(range(len(q))).difference(good):
                alpha[q[k]] *= 0.5
        return len(good)

    def _accept(self, e: list[int], found: list[bool], step, trials: _Trials) -> list[bool]:
        """Move the iterates of the envs that found a trial there; a solve ends on a step
        below ``xtol`` relative, a cost falling by less than ``ftol`` relative or than the
        noise can tell, or a zero cost. The linearization moves along only where it goes on
        (with the trial's Jacobian; else :meth:`_chord`). Returns whether each solve of ``e``
        ends (those without a trial: a minimum)."""
        s, nx = self.s, self.p.nx
        rows = _where(found)
        every = len(rows) == len(e)
        ef = e if every else [e[i] for i in rows]
        t = trials.pieces if every else {k: v[rows] for k, v in trials.pieces.items()}
        has_j = [trials.has_j[i] for i in rows]
        taken = _norms(t["alpha"][:, None] * _rows(step, rows)[:, :nx])
        size = _norms(_rows(self.theta, ef))
        flat = 0.5 * s.stat_tol**2  # a fall the noise cannot tell
        stop = [d <= s.xtol * (x + 1e-300) or c0 - c1 <= max(s.ftol * c0, flat) or c1 == 0.0
                for d, x, c0, c1 in zip(taken, size, _rows(self.cost, ef).tolist(), t["cost"].tolist())]
        self.theta = _put(self.theta, ef, t["theta"])
        self.c = _put(self.c, ef, t["c"])
        self.cost = _put(self.cost, ef, t["cost"])
        self.dcost = _put(self.dcost, ef, t["dcost"])
        with_j = [k for k, (st, j) in enumerate(zip(stop, has_j)) if not st and j]
        if with_j:  # a long step's trial had its Jacobian: the linearization moves there
            self._relinearized([ef[k] for k in with_j], *(_rows(t[k], with_j) for k in ("r", "pred", "J", "wb")))
        chord = [k for k, (st, j) in enumerate(zip(stop, has_j)) if not st and not j]
        if chord:
            for k, end in zip(chord, self._chord([ef[k] for k in chord], _rows(t["r"], chord), _rows(t["wb"], chord))):
                stop[k] = end
        if every:
            return stop
        ended = [True] * len(e)
        for i, st in zip(rows, stop):
            ended[i] = st
        return ended

    def _chord(self, e: list[int], r, wb) -> list[bool]:
        """Near the minimum: a chord step, the old Jacobian with the trial's residual
        (Gauss-Newton to first order). Below ``stat_tol`` it is taken and the solve ends;
        else the iterate is linearized afresh. Returns whether each solve ends."""
        p = self.p
        nx, nz = p.nx, p.nx + p.nb
        je = [self.joint[b] for b in e]
        step, m2 = None, None
        for joint in (True, False):
            sel = [k for k, j in enumerate(je) if j == joint]
            if not sel:
                continue
            rs, ws = _rows(r, sel), _rows(wb, sel)
            H, g = self._system([e[k] for k in sel], joint, rs, p.irls_weights(rs, ws))
            st, m = p.step(H, g, nz if (joint or not p.nb) else nx)
            if len(sel) == len(e):
                step, m2 = st, m
            else:
                if step is None:
                    step, m2 = np.zeros((len(e), nz)), np.zeros(len(e))
                step[sel], m2[sel] = st, m
        end = [x <= self._stat2 for x in m2.tolist()]
        moved = _where(end)
        if moved:
            self._move(e, moved, step)
        rest = [k for k, x in enumerate(end) if not x]
        if rest:
            envs = e if len(rest) == len(e) else [e[k] for k in rest]
            pr, pred, J = p.evaluate(envs, _rows(self.theta, envs), _rows(self.c, envs), True)
            self._relinearized(envs, pr, pred, J, _rows(wb, rest))
        return end

    def _joint_hessian(self, envs: list[int]) -> None:
        """The covariance's Hessian: the joint one at the linearization, made anew where the
        last system was the state's alone (no prior on the state, never joint)."""
        if not self.p.nb:
            return
        redo = [b for b in envs if not (self.tracked[b] or self.joint[b])]
        if redo:
            self.hessian = _put(self.hessian, redo, self._system(redo, True)[0])

    def _reject_outliers(self, envs: list[int]) -> dict[int, int]:
        """Huber's loss bounds an outlier's pull but does not remove it: pixels beyond
        ``huber_reject`` thresholds of a converged fit (no Gaussian noise gets there) are
        gross outliers (hot pixels, cosmic rays); at most ``huber_reject_max`` of the pixels
        are dropped (many would mean a wrong fit, not outliers: then none). Returns how many
        each env that dropped some dropped."""
        if not envs:
            return {}
        p, s = self.p, self.s
        valid = p.valid_at(envs)
        gross = (np.abs(_rows(self.r, envs)) * np.sqrt(_rows(self.wb, envs)) > s.huber_reject * p.delta) & valid
        if not np.count_nonzero(gross):  # the common case: none
            return {}
        n = len(envs)
        count = np.count_nonzero(gross.reshape(n, -1), axis=1).tolist()
        pixels = np.count_nonzero(valid.reshape(n, -1), axis=1).tolist()
        drop = [k for k in range(n) if 0 < count[k] <= s.huber_reject_max * pixels[k]]
        if drop:
            p.drop([envs[k] for k in drop], gross[drop])
        return {envs[k]: count[k] for k in drop}


class SolveRequest(NamedTuple):
    """A fit an IBE's update asks for: Gauss-Newton on ``window`` from ``(theta0, c0)`` under
    the prior ``(zbar, info)`` of its first frame (an update's generator yields it, or a list
    of them, and is sent the fits: :func:`~estimators.core.base.drive`, or many estimators'
    at once, :func:`estimators.core.batch.update_many`).

    Attributes:
        model: the estimator's MAP model (and its solver settings).
        window: the frames (:class:`~estimators.ibe.problem.Entry`), oldest first.
        theta0, c0: the start (nx,), (nb,).
        zbar, info: the prior on ``z = [theta, c]`` (None or zero: none).
        coarse: stop as soon as the state is within ``near`` standard deviations of the
            minimum (enough for the start-up to rank and seed from); a number: within that
            many standard deviations, instead.
    """

    model: MapModel
    window: list[Entry]
    theta0: np.ndarray
    c0: np.ndarray | None
    zbar: np.ndarray | None
    info: np.ndarray | None
    coarse: bool | float = False

    def solve(self) -> Fit:
        """The fit alone (a batch of one)."""
        problem = WindowProblem(self.model, self.window, self.zbar, self.info)
        return GaussNewton(problem, self.model.solver, coarse=self.coarse).run([self.theta0], [self.c0])[0]

    def batch_key(self) -> tuple:
        """Requests with equal keys run as one batch: one model (:meth:`MapModel.batch_key`),
        one window length and one kind (coarse or not, and a coarse solve's radius)."""
        kind = bool(self.coarse) if isinstance(self.coarse, bool) else ("radius", float(self.coarse))
        return self.model.batch_key() + (len(self.window), kind)

    @classmethod
    def solve_many(cls, requests: list[SolveRequest]) -> list[Fit]:
        """The fits of like requests (equal :meth:`batch_key`) as one batch.

        Raises:
            LinAlgError: a singular system (the dispatcher leaves the batch to ``solve()``).
        """
        first = requests[0]
        problem = BatchProblem(first.model, [(r.window, r.model.lifted, r.zbar, r.info) for r in requests])
        solver = GaussNewton(problem, first.model.solver, coarse=first.coarse)
        return solver.run([r.theta0 for r in requests], [r.c0 for r in requests] if first.model.nb else None)
