"""Property: any constructor arguments and reset options either raise a ValueError/TypeError
naming a field that was given a bad value, or give an env that resets and steps finitely.

Each argument is drawn from a sensible range most of the time and, otherwise, from a wild
set (extreme floats 1e-300..1e300 of either sign, NaN, inf, strings, bools, complex numbers,
None, containers); the wild draws are recorded with the field names an error may use.
"""

from __future__ import annotations

import warnings

import numpy as np
from hypothesis import event, given, settings
from hypothesis import strategies as st

from blur_env import (
    BandLimited,
    Camera,
    Drift,
    GaussianKernel,
    Plant,
    StrayLight,
    Timing,
    TipTiltMirrorEnv,
    Vibration,
    White,
)
from blur_env.validation import ModelWarning

WILD_FLOATS = st.one_of(
    st.sampled_from([0.0, -0.0, -1.0, 1e-300, -1e-300, 1e300, -1e300, 1e-200, 1e200, 1e39, 1e20, 1e308,
                     float("nan"), float("inf"), -float("inf")]),
    st.floats(allow_nan=True, allow_infinity=True),
)
WILD = st.one_of(
    WILD_FLOATS,
    st.sampled_from(["1.5", "abc", "", b"1", True, False, np.True_, 1j, 1.0 + 0j, np.complex128(2.0), None,
                     [1.0], {}, (), [[1.0, 2.0], [3.0]]]),
    st.integers(-(10**6), 10**6),
)
# the kernel and stray light take every wild value (kernel.py bounds sigma itself)
WILD_KERNEL = WILD
WILD_INT = st.one_of(
    st.sampled_from([-1, 0, 10**9, 10**30, 1.5, 2.0, True, "3", None, np.int64(3), float("nan")]),
    WILD,
)


class Draw:
    """Draws arguments and remembers which were wild, with the names an error may give them."""

    def __init__(self, draw):
        self.draw = draw
        self.wild: dict[str, tuple[str, ...]] = {}
        # percent of the fields drawn wild, per group: the components' many fields would
        # otherwise hide the env's and reset's checks behind their own errors
        rates = st.sampled_from([0, 3, 6, 12, 25])
        self.rate = {"component": draw(rates), "env": draw(rates)}
        if draw(st.booleans()):
            self.rate["component"] = 0

    def __call__(self, name: str, good, wild=WILD, names: tuple[str, ...] = (), group: str = "component"):
        if self.draw(st.integers(0, 99)) < self.rate[group]:
            value = self.draw(wild)
            self.wild[name] = (name, *names)
            return value
        return self.draw(good)


@st.composite
def scenarios(draw):
    d = Draw(draw)
    pos = lambda lo, hi: st.floats(lo, hi)  # noqa: E731 - a range of sensible values
    out: dict = {"d": d}

    def plant():
        entries = {k: d(f"Plant.{k}", v, names=("plant", "overflows at Tf")) for k, v in (
            ("A", st.tuples(pos(-500, 50), pos(-500, 500), pos(-10, 10), pos(-50, 5))),
            ("B", pos(0.1, 10)),
            ("C", pos(1, 1e3)),
        )}
        A = entries["A"]
        A = [[A[0], A[1]], [A[2], A[3]]] if isinstance(A, tuple) and len(A) == 4 else A
        return Plant(A=A, B=[entries["B"], 0.0], C=[0.0, entries["C"]])

    def timing():
        N = d("Timing.frame_steps", st.integers(2, 60), WILD_INT, names=("Timing",))
        good_ne = st.integers(1, N - 1) if isinstance(N, int) and not isinstance(N, bool) and 2 <= N <= 60 \
            else st.integers(1, 10)
        return Timing(
            tf=d("Timing.tf", pos(1e-5, 1e-2), names=("Timing", "overflows at Tf")),
            frame_steps=N,
            exposure_steps=d("Timing.exposure_steps", good_ne, WILD_INT, names=("Timing",)),
            start_step=d("Timing.start_step", st.integers(0, 20), WILD_INT),
            readout_steps=d("Timing.readout_steps", st.integers(0, 10), WILD_INT),
        )

    def camera():
        H, W = draw(st.sampled_from([(1, 64), (1, 400), (12, 16)]))
        sigma = d("GaussianKernel.sigma", pos(0.5, 8.0), WILD_KERNEL, names=("kernel.sigma",))
        peak = d("GaussianKernel.peak", pos(10.0, 1e6), names=("kernel.peak",))
        kernel = GaussianKernel(sigma=sigma, peak=peak, center=(W / 2, (H - 1) / 2))
        stray = None
        if draw(st.booleans()):
            stray = StrayLight(
                peak=d("StrayLight.peak", pos(1.0, 1e3), names=("stray_light.peak", "stray light")),
                sigma=d("StrayLight.sigma", pos(1.0, 1e3), WILD_KERNEL, names=("stray_light", "stray light")),
                center=(d("StrayLight.center", pos(-100, 500), WILD_KERNEL), 0.0),
            )
        gain = draw(st.one_of(st.none(), st.just(0)))
        if gain is not None:
            gain = d("Camera.gain", pos(0.1, 100.0), names=("photo-electrons",))
        bits = draw(st.one_of(st.none(), st.just(0)))
        if bits is not None:
            bits = d("Camera.bits", st.integers(1, 16), WILD_INT)
        return Camera(
            shape=(H, W), kernel=kernel, gain=gain, bits=bits, stray_light=stray,
            read_noise=d("Camera.read_noise", pos(0.0, 50.0)),
            background=d("Camera.background", pos(0.0, 1e3), names=("photo-electrons", "expected counts")),
        )

    def disturbance():
        kind = draw(st.sampled_from(["none", "white", "vibration", "band_limited", "drift"]))
        if kind == "white":
            return White(std=d("White.std", pos(0.0, 50.0), names=("disturbance",)))
        if kind == "vibration":
            f = d("Vibration.frequencies", st.lists(pos(0.0, 100.0), min_size=1, max_size=3),
                  st.one_of(WILD, st.lists(WILD_FLOATS, min_size=1, max_size=2)), names=("Vibration.amplitudes",))
            n = len(f) if isinstance(f, list) else 1
            a = d("Vibration.amplitudes", st.lists(pos(-50.0, 50.0), min_size=n, max_size=n),
                  st.one_of(WILD, st.lists(WILD_FLOATS, min_size=n, max_size=n)), names=("disturbance",))
            return Vibration(frequencies=f, amplitudes=a)
        if kind == "band_limited":
            return BandLimited(std=d("BandLimited.std", pos(0.0, 50.0), names=("disturbance",)),
                               cutoff=d("BandLimited.cutoff", pos(0.1, 100.0)))
        if kind == "drift":
            return Drift(offset=d("Drift.offset", pos(-50.0, 50.0), names=("disturbance",)),
                         amplitude=d("Drift.amplitude", pos(-50.0, 50.0), names=("disturbance",)),
                         frequency=d("Drift.frequency", pos(0.0, 10.0)))
        return None

    def default():
        """True half the time: the argument is left at its default (None)."""
        return draw(st.booleans())

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy overflow or complex-cast warning (nor in reset below)
        warnings.filterwarnings("ignore", category=ModelWarning)  # drawn plants may be unstable on purpose
        try:
            out["kwargs"] = {
                "plant": plant() if draw(st.booleans()) else None,
                "timing": timing(),
                "camera": camera(),
                "disturbance": disturbance(),
                "axes": d("axes", st.just(1), WILD_INT, group="env"),
                "reward_scale": None if default() else d("reward_scale", pos(0.1, 100.0), group="env"),
                "action_penalty": d("action_penalty", pos(0.0, 10.0), group="env"),
                "action_scale": None if default() else d("action_scale", pos(1e-3, 1e3), group="env"),
                "init_spread": d("init_spread", pos(0.0, 2.0), group="env"),
                "reference": None if default() else d("reference", pos(-100.0, 100.0), group="env"),
                "max_frames": None if default() else d("max_frames", st.integers(1, 5), WILD_INT, group="env"),
            }
        except (ValueError, TypeError) as exc:  # a component rejected its argument: checked below
            out["error"] = exc
            return out
    state = None
    if draw(st.booleans()):
        state = d("options", st.lists(pos(-0.5, 0.5), min_size=2, max_size=2),
                  st.one_of(WILD, st.lists(WILD, min_size=2, max_size=2)), names=("state",), group="env")
    out["options"] = d("options", st.just(None if state is None else {"state": state}),
                       st.sampled_from([[("state", [0.0, 0.0])], "state", 3, {"State": [0, 0]}]), group="env")
    out["actions"] = draw(st.lists(st.floats(-2.0, 2.0), min_size=1, max_size=1))
    return out


def _names_a_wild_field(exc: Exception, wild: dict) -> bool:
    text = str(exc).lower()
    return any(n.lower() in text for names in wild.values() for n in names)


@settings(max_examples=80, deadline=None, derandomize=True, database=None)
@given(scenarios())
def test_bad_arguments_raise_naming_the_field_or_the_env_runs_finitely(case):
    wild = case["d"].wild
    if "error" in case:
        exc = case["error"]
        event("a component raised")
        assert wild, f"sensible arguments raised {exc!r}"
        assert _names_a_wild_field(exc, wild), f"{exc!r} names none of {sorted(wild)}"
        return
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy overflow or complex-cast warning either
        warnings.filterwarnings("ignore", category=ModelWarning)
        try:
            env = TipTiltMirrorEnv(**case["kwargs"])
            obs, info = env.reset(seed=0, options=case["options"])
        except (ValueError, TypeError) as exc:
            event("the env or reset raised")
            assert wild, f"sensible arguments raised {exc!r}"
            assert _names_a_wild_field(exc, wild), f"{exc!r} names none of {sorted(wild)}"
            return
        event("the env ran" + (" (wild arguments)" if wild else ""))
        assert np.all(np.isfinite(info["state"])) and np.all(np.isfinite(obs["image"]))
        steps = min(env.timing.delivery_step(0) + 2, 150)  # up to the first frame
        for k in range(steps):
            action = np.full(env.axes, case["actions"][0] * (-1) ** k, dtype=np.float32)
            obs, reward, terminated, truncated, info = env.step(action)
            assert np.isfinite(reward)
            assert np.all(np.isfinite(info["state"])) and np.all(np.isfinite(info["output"]))
            assert np.all(np.isfinite(obs["image"]))
            if terminated or truncated:
                break
