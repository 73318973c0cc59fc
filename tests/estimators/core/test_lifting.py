"""Lifting (eq. 7-9, 23-24): the paper scene's vectors, the fast recursion, the first moment."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from blur_env import Camera, GaussianKernel, Plant, Timing, discretize, image_moment
from estimators.core.lifting import fast_trajectory, lift

SETTINGS = settings(max_examples=30, deadline=None, derandomize=True, database=None)


def _noiseless(shape, kernel) -> Camera:
    return Camera(shape=shape, kernel=kernel, read_noise=0, gain=None, bits=None, background=0)


def _scene(d: dict):
    """The model of the test vector of tests/data/README.md."""
    plant = Plant(A=d["Ac"], B=d["Bc"], C=d["C"])
    timing = Timing(
        tf=float(d["tf"]),
        frame_steps=int(d["frame_steps"]),
        exposure_steps=int(d["exposure_steps"]),
    )
    kernel = GaussianKernel(sigma=float(d["sigma"]), peak=float(d["peak"]), center=d["center"])
    cam = _noiseless(tuple(int(s) for s in d["shape"]), kernel)
    return d, plant, timing, cam


def _random_stable(rng: np.random.Generator, n: int) -> Plant:
    M = rng.normal(size=(n, n)) * rng.uniform(0.5, 30.0)
    shift = np.max(np.linalg.eigvals(M).real) + rng.uniform(0.1, 5.0)
    return Plant(
        A=M - shift * np.eye(n),
        B=rng.normal(size=(n, 1)),
        C=rng.normal(size=(1, n)),
        D=rng.normal(size=(1, 1)),
    )


def test_paper_scene_states_and_outputs(paper_vector):
    d, plant, timing, _ = _scene(paper_vector)
    lf = lift(plant, timing)
    np.testing.assert_allclose(lf.A, d["Ad"], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(lf.B, d["Bd"], rtol=1e-12, atol=1e-18)
    x0, u = d["x0"], d["inputs"][:, None]
    scale = np.abs(d["states"]).max()
    np.testing.assert_allclose(lf.next_start(x0, u), d["states"][-1], rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(fast_trajectory(lf, x0, u), d["states"], rtol=0, atol=1e-12 * scale)
    y = lf.exposure_outputs(x0, u)
    assert y.shape == (timing.exposure_steps, 1)
    np.testing.assert_allclose(y[:, 0], d["outputs"][: timing.exposure_steps], rtol=0, atol=1e-9)


def test_paper_scene_first_moment_and_image(paper_vector):
    d, plant, timing, cam = _scene(paper_vector)
    lf = lift(plant, timing)
    x0, u = d["x0"], d["inputs"]
    m1 = cam.kernel.moment(1, 0) + lf.Cs @ x0 + lf.Ds @ u
    np.testing.assert_allclose(m1, [d["first_moment"]], rtol=1e-12)
    image = cam.expected(lf.exposure_outputs(x0, u[:, None]), timing.tf)
    np.testing.assert_allclose(image, d["image"], rtol=0, atol=1e-9 * d["image"].max())
    np.testing.assert_allclose(image_moment(image, 1), d["first_moment"], rtol=1e-12)


def test_two_axes_blocks():
    timing = Timing(frame_steps=40, exposure_steps=10)
    p0 = Plant.fsm()
    p1 = Plant(A=[[0.0, -100.0], [1.0, -2.0]], B=[[1.0], [0.0]], C=[[0.0, 500.0]])
    lf = lift([p0, p1], timing, axes=2)
    l0, l1 = lift(p0, timing), lift(p1, timing)
    np.testing.assert_allclose(lf.As[:2, :2], l0.As)
    np.testing.assert_allclose(lf.As[2:, 2:], l1.As)
    assert np.all(lf.As[:2, 2:] == 0) and np.all(lf.As[2:, :2] == 0)
    rng = np.random.default_rng(3)
    x = rng.normal(size=4)
    u = rng.normal(size=(40, 2))
    y = lf.exposure_outputs(x, u)
    np.testing.assert_allclose(y[:, 0], l0.exposure_outputs(x[:2], u[:, :1])[:, 0], atol=1e-12)
    np.testing.assert_allclose(y[:, 1], l1.exposure_outputs(x[2:], u[:, 1:])[:, 0], atol=1e-12)
    np.testing.assert_allclose(
        lf.next_start(x, u),
        np.concatenate([l0.next_start(x[:2], u[:, :1]), l1.next_start(x[2:], u[:, 1:])]),
        atol=1e-12,
    )


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 3),
    N=st.integers(2, 60),
    ne_frac=st.floats(0.0, 1.0),
    tf=st.floats(1e-4, 1e-2),
)
def test_next_start_and_outputs_match_fast_recursion(seed, n, N, ne_frac, tf):
    rng = np.random.default_rng(seed)
    plant = _random_stable(rng, n)
    Ne = 1 + min(int(ne_frac * (N - 1)), N - 2)
    timing = Timing(tf=tf, frame_steps=N, exposure_steps=Ne)
    lf = lift(plant, timing)
    d = discretize(plant, tf)
    x0 = rng.normal(size=n)
    u = rng.normal(size=(N, 1))
    x = np.empty((N + 1, n))
    x[0] = x0
    for k in range(N):  # the reference: the plain fast recursion
        x[k + 1] = d.A @ x[k] + d.B[:, 0] * u[k, 0]
    y = x[:Ne] @ d.C[0] + d.D[0, 0] * u[:Ne, 0]
    scale = max(np.abs(x).max(), np.abs(u).max())
    np.testing.assert_allclose(lf.next_start(x0, u), x[N], rtol=0, atol=1e-10 * scale)
    yscale = max(np.abs(y).max(), 1.0)
    np.testing.assert_allclose(lf.exposure_outputs(x0, u)[:, 0], y, rtol=0, atol=1e-10 * yscale)
    np.testing.assert_allclose(fast_trajectory(lf, x0, u), x, rtol=0, atol=1e-10 * scale)
    # the first moment's lifted output is the exposure mean of the outputs (eq. 23-24)
    np.testing.assert_allclose(lf.Cs @ x0 + lf.Ds @ u[:, 0], [y.mean()], atol=1e-10 * yscale)


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 3),
    sigma=st.floats(2.0, 20.0),
    amplitude=st.floats(1.0, 300.0),
)
def test_first_moment_equals_image_moment_of_render(seed, n, sigma, amplitude):
    rng = np.random.default_rng(seed)
    plant = _random_stable(rng, n)
    timing = Timing(tf=1e-3, frame_steps=50, exposure_steps=20)
    lf = lift(plant, timing)
    x = rng.normal(size=n)
    u = rng.normal(size=(50, 1))
    y = lf.exposure_outputs(x, u)
    k = amplitude / max(np.abs(y).max(), 1e-12)  # linear: scale the path to fit the sensor
    x, u = x * k, u * k
    cam = _noiseless((1, 1400), GaussianKernel(sigma=sigma, peak=1000.0, center=(700.0, 0.0)))
    image = cam.expected(lf.exposure_outputs(x, u), timing.tf)
    m1 = cam.kernel.moment(1, 0) + lf.Cs @ x + lf.Ds @ u[:, 0]
    np.testing.assert_allclose(image_moment(image, 1), m1[0], rtol=0, atol=1e-8)


@settings(max_examples=25, deadline=None, derandomize=True, database=None)
@given(K=st.integers(0, 70), seed=st.integers(0, 2**31 - 1), axes=st.sampled_from([1, 2]))
def test_fast_trajectory_scan_equals_the_recursion(K, seed, axes):
    """The log-depth affine scan reproduces x(k+1) = A x(k) + B u(k) step by step."""
    rng = np.random.default_rng(seed)
    L = lift(Plant.fsm(), Timing(frame_steps=80, exposure_steps=20), axes)
    x0 = rng.normal(size=L.nx)
    u = rng.normal(0, 30, size=(K, axes))
    want = [x0]
    for k in range(K):
        want.append(L.A @ want[-1] + L.B @ u[k])
    np.testing.assert_allclose(fast_trajectory(L, x0, u), np.array(want), rtol=1e-9, atol=1e-9)


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 4), m=st.integers(1, 2), steps=st.integers(0, 60))
def test_held_input_map_equals_stepping_one_by_one(seed, n, m, steps):
    """x(k+M) = A^M x + G_M u is M steps of x <- A x + B u under the same u."""
    from estimators.core.lifting import held_input_map

    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= 0.99 / max(1.0, float(np.max(np.abs(np.linalg.eigvals(A)))))  # stable: no overflow over 60 steps
    B = rng.normal(size=(n, m))
    x, u = rng.normal(size=n), rng.normal(size=m)
    H = held_input_map(A, B, steps)
    expected = x.copy()
    for _ in range(steps):
        expected = A @ expected + B @ u
    np.testing.assert_allclose(H @ np.concatenate([x, u]), expected, rtol=1e-9, atol=1e-9)
