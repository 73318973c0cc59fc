"""What :func:`~estimators.sysid.identify.identify` returns: the identified model and its uncertainty.

The model is written as a hardware config (:mod:`blur_env.config`): ``[[plant.axis]]``,
``[timing]``, ``[camera]`` and ``[env]`` in the config's own schema, the parameters with their
standard deviations as comments above them, so that ``blur-env compare --config model.toml``
and ``blur-env estimate REC.npz --model model.toml`` read the same file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from blur_env.camera import Camera
from blur_env.config import config_to_dict, dumps_toml
from blur_env.errors import InvalidValueError
from blur_env.files import atomic_write_text
from blur_env.plant import Plant
from blur_env.timing import Timing

from ..core.calibration import PsfCalibration

__all__ = ["Identification"]


@dataclass(frozen=True, eq=False)
class Identification:
    """An identified model: the plants and camera, the parameters and their Fisher covariance.

    Attributes:
        plants: one identified :class:`~blur_env.plant.Plant` per axis (the nominal's state
            coordinates, :mod:`estimators.sysid.model`).
        camera: the recording's camera with the identified kernel.
        timing: the recording's timing.
        axes: the mirror's axes.
        names: the parameters' names, in the order of ``values`` and ``cov``: per axis
            (:attr:`parametrization`) ``axis{a}.natural_frequency`` (rad/s),
            ``axis{a}.damping`` (ratio), ``axis{a}.gain`` (DC gain, pixels per unit input),
            with a lag ``axis{a}.lag_rate`` (p, rad/s), or the canonical coefficients
            ``axis{a}.a0 .. a{n-1}``, ``axis{a}.b0 .. b{n-1}``; and with the kernel
            ``kernel.brightness`` (the peak factor f of ``kernel.scaled(f, s)`` on the
            recording's kernel: the peak is f times the recording's, the flux f s times
            it on a row sensor, f sx sy on a 2-D one) and ``kernel.width`` (s;
            ``kernel.width_x``, ``kernel.width_y`` on a 2-D sensor).
        values: (P,) the maximum-likelihood values.
        cov: (P, P) their covariance, the inverse Fisher information with every frame's
            state marginalized (the kernel factors by the delta method from their logs).
        x0: (J, nx) every frame's x(j, 0) at the optimum.
        cost: the negative log-likelihood at the optimum (up to its constant).
        iterations: Levenberg-Marquardt iterations taken.
        converged: whether the fit stopped on its tolerance (not on ``max_iter``).
        frames: J, the frames used.
        chi2_dof: the goodness of fit, the weighted residual ``chi2 = 2 cost`` (pixels
            by their noise variance, continuity residuals by ``Q``) per degree of freedom
            ``dof``: near 1 when the model fits the frames (NaN when ``dof <= 0``).
        dof: the valid pixels plus the continuity residuals ``(J - 1) nx`` less the
            unknowns ``J nx + P``.
        tie_chi2: the continuity residuals' part of ``chi2`` per residual, ``e^T Q^-1 e /
            ((J - 1) nx)``: at most about 1 when ``Q`` covers the recording's disturbance.
        process_noise: the factor ``q`` of ``Q = q Q_ibe`` the fit used (chosen from the
            data unless given; None where a matrix ``Q`` was given).
        Q: (nx, nx) the process noise per frame period the fit used.
        problems: what makes the fit poor, one sentence each (empty for a good fit;
            :class:`~estimators.sysid.identify.IdentificationWarning` warned each).
        parametrization: the plant's parametrization: ``"second_order"``, ``"lag"`` (the
            mirror behind a lag) or ``"canonical"`` (:mod:`estimators.sysid.model`).
        derived_names: the physical figures derived from the parameters, where they exist
            (the canonical form's per axis: ``axis{a}.natural_frequency``, ``.damping`` of
            each complex pole pair, ``.rate`` of each real pole, ``.gain`` the DC gain;
            :meth:`~estimators.sysid.model.CanonicalModel.derived`); empty when the
            parameters are physical themselves.
        derived_values: (k,) their values (required with ``derived_names``; None without).
        derived_cov: (k, k) their covariance by the delta method from ``cov`` (required
            with ``derived_names``; NaN in the rows of a repeated pole's figures, which have
            no delta-method std).
        psf: with ``kernel="sampled"``, the :class:`~estimators.core.calibration.PsfCalibration`
            of the camera's :class:`~blur_env.kernel.SampledKernel` from the streaks (every
            sample's std, the flux's and the centre's; the table is held in ``cov``'s fit);
            None otherwise.
        rounds_kept: with ``kernel="sampled"``, the rounds (table, then plant and states)
            whose refit was kept (:func:`~estimators.sysid.psf.identify_sampled`); None
            otherwise.
    """

    plants: tuple[Plant, ...]
    camera: Camera
    timing: Timing
    axes: int
    names: tuple[str, ...]
    values: np.ndarray
    cov: np.ndarray
    x0: np.ndarray
    cost: float
    iterations: int
    converged: bool
    frames: int
    chi2_dof: float = float("nan")
    dof: int = 0
    tie_chi2: float = float("nan")
    process_noise: float | None = None
    Q: np.ndarray | None = None
    problems: tuple[str, ...] = ()
    parametrization: str = "second_order"
    derived_names: tuple[str, ...] = ()
    derived_values: np.ndarray | None = None
    derived_cov: np.ndarray | None = None
    psf: PsfCalibration | None = None
    rounds_kept: int | None = None

    def __post_init__(self) -> None:
        """Freeze the arrays; check the derived figures' values and covariance against their names.

        Raises:
            InvalidValueError: ``derived_values`` or ``derived_cov`` missing or not of shape
                ``(k,)``, ``(k, k)`` for the ``k`` :attr:`derived_names` (field the attribute).
        """
        object.__setattr__(self, "problems", tuple(str(p) for p in self.problems))
        if self.Q is not None:
            Q = np.array(self.Q, dtype=float)
            Q.setflags(write=False)
            object.__setattr__(self, "Q", Q)
        object.__setattr__(self, "derived_names", tuple(str(n) for n in self.derived_names))
        k = len(self.derived_names)
        for name, shape in (("derived_values", (k,)), ("derived_cov", (k, k))):
            value = getattr(self, name)
            if value is None and k == 0:  # no derived figures: empty arrays
                object.__setattr__(self, name, np.zeros(shape))
            elif value is None or np.shape(value) != shape:
                got = "None" if value is None else f"shape {np.shape(value)}"
                raise InvalidValueError(f"Identification.{name} must have shape {shape} for the {k} derived_names "
                                        f"{list(self.derived_names)}, got {got}", f"Identification.{name}")
        for name in ("values", "cov", "x0", "derived_values", "derived_cov"):
            arr = np.array(getattr(self, name), dtype=float)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def params(self) -> dict[str, float]:
        """Parameter name -> identified value."""
        return dict(zip(self.names, (float(v) for v in self.values)))

    @property
    def std(self) -> dict[str, float]:
        """Parameter name -> standard deviation, ``sqrt(diag(cov))``."""
        return dict(zip(self.names, (float(v) for v in np.sqrt(np.diag(self.cov)))))

    @property
    def derived(self) -> dict[str, float]:
        """Derived figure name -> value (:attr:`derived_names`)."""
        return dict(zip(self.derived_names, (float(v) for v in self.derived_values)))

    @property
    def derived_std(self) -> dict[str, float]:
        """Derived figure name -> standard deviation, ``sqrt(diag(derived_cov))``."""
        return dict(zip(self.derived_names, (float(v) for v in np.sqrt(np.diag(self.derived_cov)))))

    def model_kwargs(self) -> dict:
        """The model keywords shared by IBE, MBE1 and MomentEKF: ``IBE(**ident.model_kwargs())``.

        Returns:
            ``{"plant": list(plants), "timing": timing, "camera": camera, "axes": axes}``
            (the plants of the nominal's order and state count, its ``C`` and ``D``: the
            output ``C x`` means what it means on the nominal, and every frame's x(j, 0) is in
            :attr:`x0`; the other states are the nominal's only where the parametrization
            keeps them, :mod:`estimators.sysid.model`: a canonical fit of a mirror behind a
            lag gives the right output but not the mirror's rate nor the actuator state).
        """
        return {"plant": list(self.plants), "timing": self.timing, "camera": self.camera, "axes": self.axes}

    def dumps(self) -> str:
        """The identified model as a TOML config (:mod:`blur_env.config`'s schema), the
        parameters and standard deviations as comments first.

        Raises:
            ValueError: the camera cannot be written as a config (an array of stray light).
        """
        width = max(len(n) for n in self.names)
        q = "a given matrix" if self.process_noise is None else f"{self.process_noise:.3g} times the IBE's Q"
        lines = [f"# identified by estimators.identify (plant {self.parametrization!r}) from {self.frames} frames "
                 f"({self.iterations} iterations, {'converged' if self.converged else 'NOT converged'})",
                 f"# goodness of fit: chi2 per degree of freedom {self.chi2_dof:.4g} ({self.dof} degrees of "
                 f"freedom; near 1 when the model fits the frames); process noise {q}"]
        lines += [f"# WARNING: {p}" for p in self.problems]
        lines += ["# parameter = value +- standard deviation (Fisher information, states marginalized);",
                  "# kernel.brightness is the peak factor f of the recording's kernel, kernel.width its width factor"]
        std = self.std
        lines += [f"#   {n:<{width}} = {v:.10g} +- {std[n]:.3g}" for n, v in self.params.items()]
        if self.derived_names:
            dstd = self.derived_std
            dwidth = max(len(n) for n in self.derived_names)
            lines += ["# derived from them (delta method):"]
            lines += [f"#   {n:<{dwidth}} = {v:.10g} +- {dstd[n]:.3g}" for n, v in self.derived.items()]
        if self.psf is not None:  # kernel="sampled": the table's uncertainty (held in the plant's fit)
            p = self.psf
            lines += [f"# kernel: a sampled PSF from the streaks ({p.table.shape[0]} x {p.table.shape[1]} samples, "
                      f"oversampling {p.oversampling}, chi2 per degree of freedom {p.chi2:.4g}, rounds kept "
                      f"{self.rounds_kept}), held in the fit "
                      f"above; its light {p.flux:.8g} +- {p.flux_std:.3g} counts/s, centre "
                      f"({p.center[0]:.6g}, {p.center[1]:.6g}) +- ({p.center_std[0]:.2g}, {p.center_std[1]:.2g}) "
                      f"px, largest sample std {float(p.std.max()):.3g}"]
        body = dumps_toml(config_to_dict(plant=list(self.plants), timing=self.timing, camera=self.camera,
                                         axes=self.axes))
        return "\n".join(lines) + "\n" + body

    def to_toml(self, path: str | os.PathLike) -> None:
        """Write :meth:`dumps` to ``path`` atomically (:func:`blur_env.files.atomic_write_text`).

        Raises:
            ValueError: as :meth:`dumps`.
            OSError: the file cannot be written (an existing one is left as it was).
        """
        atomic_write_text(path, self.dumps())
