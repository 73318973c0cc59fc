"""IBE.take_over, the hand-over Adaptive swaps its model with: an IBE that takes over from one
of its own model goes on bit for bit as the one it replaces.

The worlds are the paper's (``blur-env record``), seen through a model whose spot is 10 %
wider than the truth's (the nuisance is refuted off its anchor within the run) and with
stray light on the first frames (the cold start holds the nuisance while it settles): what
the hand-over must keep is then more than the state and its covariance.
"""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest

from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.kernel import StrayLight
from estimators import IBE
from estimators.experiments.episode import paper_setup
from estimators.experiments.logs import record


@pytest.fixture(scope="module")
def recordings():
    """``{"wide": ..., "stray": ...}``: 16 frames of the paper's world, the model's spot 10 %
    wider than the truth's; and 8 frames with stray light the model does not know of."""
    rec = record(paper_setup(frames=16), 3)
    wide = dataclasses.replace(rec, camera=dataclasses.replace(rec.camera, kernel=rec.camera.kernel.scaled(1.0, 1.1)))
    light = StrayLight(peak=400.0, center=(300.0, 0.0), sigma=60.0)
    lit = record(paper_setup(frames=8, camera=dataclasses.replace(rec.camera, stray_light=light)), 4)
    return {"wide": wide, "stray": lit}


def _states(est: IBE) -> tuple:
    """What an update leaves behind that the next one reads, as arrays to compare."""
    nu = est.nuisance_estimate
    bg = est.background_image
    return (est.x_post, est.P_post, est.x_next, est.P_next, nu[0], nu[1], bg, est._settle, est._anchor)


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(a, b, equal_nan=True)
    return a == b


@pytest.mark.parametrize("world, swaps", [
    ("wide", "every"),  # a new IBE on every frame: the start-up's contest is handed over too
    ("wide", (3, 7, 8, 12)),
    ("stray", (1, 2, 4)),  # inside the cold start's hold of the nuisance on stray light
])
def test_an_ibe_of_its_own_model_goes_on_bit_for_bit(recordings, world, swaps):
    rec = recordings[world]
    frames, inputs = rec.frames, rec.inputs
    through = IBE(**rec.model_kwargs())
    est = IBE(**rec.model_kwargs())
    reads = []
    for j, (Y, u) in enumerate(zip(frames, inputs)):
        if j and (swaps == "every" or j in swaps):
            new = IBE(**rec.model_kwargs())
            new.take_over(est)
            est = new
        a, b = through.update(Y, u), est.update(Y, u)
        assert np.array_equal(a, b), j
        for x, y in zip(_states(through), _states(est)):
            assert _same(x, y), j
        reads.append(through._settle)
    assert est.frame == through.frame == len(frames) - 1
    if world == "wide":  # the world made the (width's) anchor go: the hand-over had it to keep
        assert not np.all(through._anchor)
    else:  # and the stray light held the nuisance on frames the hand-overs fell in
        assert max(reads[:3]) > 0


#: What an update may leave changed that is no per-frame state: caches of the model (the
#: solver's model, the start-up's search with its lazily built tables, the baseline level,
#: the plant's fast modes) and what take_over rebuilds from ``other``'s background kind once
#: the compact-light map has switched it to its fine basis (the basis and its priors).
MODEL_CACHES = {"_baseline", "_candidates", "model", "_fast_modes",
                "_bg", "nb", "nc", "_c_info0", "_c_info_clean", "_Qz", "_F", "_coarse"}


def _pickled(value) -> bytes:
    return pickle.dumps(value)


@pytest.mark.parametrize("world, frames", [("wide", 10), ("stray", 2)])  # stray: the nuisance held
def test_every_state_an_update_leaves_is_handed_over(recordings, world, frames):
    """Every attribute an update leaves other than a fresh IBE's (or adds) is in
    ``IBE.CARRIED`` or is a cache of the model, and after the hand-over every attribute but
    those caches equals the old one's (as pickled): an attribute added to the IBE's
    per-frame state and missing from ``IBE.CARRIED`` is found here, not in a long run."""
    rec = recordings[world]
    fresh = vars(IBE(**rec.model_kwargs()))
    old = IBE(**rec.model_kwargs())
    for Y, u in zip(rec.frames[:frames], rec.inputs[:frames]):
        old.update(Y, u)
    changed = {name for name, value in vars(old).items()
               if name not in fresh or _pickled(value) != _pickled(fresh[name])}
    assert changed - set(IBE.CARRIED) <= MODEL_CACHES, changed - set(IBE.CARRIED)
    assert set(IBE.CARRIED) <= set(fresh)  # every carried name is one the IBE has
    assert len(changed & set(IBE.CARRIED)) > 15
    if world == "stray":
        assert old._settle > 0  # the hold is on: a state to hand over
    # a state an update can leave that this run did not: one frame with the spot off the
    # sensor (the count the divergence check restarts on); handed over as well
    old._off_sensor = 1
    new = IBE(**rec.model_kwargs())
    new.take_over(old)
    for name, value in vars(old).items():
        if name not in MODEL_CACHES:
            assert _pickled(getattr(new, name)) == _pickled(value), name
    # copies: running the new one on leaves the old as it was
    x_next, nu = old.x_next.copy(), old.nuisance_estimate[0].copy()
    new.update(rec.frames[frames], rec.inputs[frames])
    assert np.array_equal(old.x_next, x_next) and np.array_equal(old.nuisance_estimate[0], nu)
    assert old.frame == frames - 1 and new.frame == frames


def test_the_hand_over_keeps_what_the_old_state_shared(recordings):
    """After a skipped frame ``_c_post`` is ``_c_prior``: the copy keeps them one object."""
    rec = recordings["wide"]
    old = IBE(**rec.model_kwargs())
    for Y, u in zip(rec.frames[:3], rec.inputs[:3]):
        old.update(Y, u)
    old._c_post = old._c_prior  # as a skipped frame leaves them
    new = IBE(**rec.model_kwargs())
    new.take_over(old)
    assert new._c_post is new._c_prior and new._c_prior is not old._c_prior


@pytest.mark.parametrize("n0", [1, 2, 3, 6])  # 1: the start-up's contest is open
def test_a_shifted_hand_over_goes_on_as_the_old_ibe(n0):
    """After ``take_over(old, kernel_shift)`` to the camera whose kernel is the old one's
    scaled by ``exp(kernel_shift)`` (the anchor kept as the old one's), the next update is
    the old IBE's exactly: every carried mean of the nuisance (the window's, an open
    contest's) is re-expressed about the new kernel, so the kernel rendered is the same."""
    from sysid_worlds import off_recording

    kernel_off = {"natural_frequency": 1.0, "damping": 1.0, "gain": 1.0, "brightness": 1.1, "width": 1.05}
    _, nominal, _ = off_recording(5, kernel_off, frames=n0 + 3)
    shift = np.array([-0.04, -0.02])
    camera = dataclasses.replace(nominal.camera, kernel=nominal.camera.kernel.scaled(*np.exp(shift)))
    old = IBE(**nominal.model_kwargs())
    for Y, u in zip(nominal.frames[:n0], nominal.inputs[:n0]):
        old.update(Y, u)
    if n0 == 1:
        assert old.tracking.contest is not None  # the contest's hypotheses are shifted too
    new = IBE(**dict(nominal.model_kwargs(), camera=camera))
    new.take_over(old, kernel_shift=shift)
    assert np.all(new._anchor)
    new._anchor = old._anchor.copy()  # the anchor re-set at the new kernel is the one difference
    a = old.update(nominal.frames[n0], nominal.inputs[n0])
    b = new.update(nominal.frames[n0], nominal.inputs[n0])
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(new.nuisance_estimate[0], old.nuisance_estimate[0] - shift, rtol=0, atol=1e-12)
    for j in (n0 + 1, n0 + 2):  # and the frames after it stay close
        a = old.update(nominal.frames[j], nominal.inputs[j])
        b = new.update(nominal.frames[j], nominal.inputs[j])
        assert np.max(np.abs(a - b)) <= 1e-4 * np.max(np.abs(a)), j


def test_another_model_predicts_from_the_coming_frame(recordings):
    """An IBE of another plant takes the old one's prior as it is and predicts with its own."""
    from sysid_worlds import mirror

    rec = recordings["wide"]
    old = IBE(**rec.model_kwargs())
    for Y, u in zip(rec.frames[:4], rec.inputs[:4]):
        old.update(Y, u)
    new = IBE(**dict(rec.model_kwargs(), plant=mirror(21.0)))
    new.take_over(old)
    assert np.array_equal(new.x_next, old.x_next) and np.array_equal(new.P_next, old.P_next)
    x = new.update(rec.frames[4], rec.inputs[4])
    assert np.allclose(new.x_next, new.lifted.next_start(x, rec.inputs[4]))
    assert not np.allclose(new.x_next, old.lifted.next_start(x, rec.inputs[4]))


def test_a_mismatch_is_refused_naming_it(recordings):
    rec = recordings["wide"]
    est = IBE(**rec.model_kwargs())
    with pytest.raises(InvalidInputError, match="take_over: other must be an IBE") as info:
        est.take_over("ibe")
    assert info.value.field == "other"
    with pytest.raises(InvalidValueError, match=r"sizes differ: \(axes, sensor shape, nx, nb, nn\)") as info:
        est.take_over(IBE(**rec.model_kwargs(), nuisance=None))
    assert info.value.field == "other"
    with pytest.raises(InvalidValueError, match="sizes differ"):
        est.take_over(IBE(**rec.model_kwargs(), background=None))
    with pytest.raises(InvalidValueError, match="sizes differ"):  # another knot spacing: other functions
        est.take_over(IBE(**rec.model_kwargs(), background_spacing=45.0))
    half = dataclasses.replace(rec.timing, frame_steps=rec.timing.frame_steps // 2)  # its window's inputs: N = 200
    with pytest.raises(InvalidValueError, match="take_over: other's timing") as info:
        est.take_over(IBE(**dict(rec.model_kwargs(), timing=half)))
    assert info.value.field == "other"
    for shift in ([0.1], [0.1, np.nan], [0.0, 0.1, 0.2]):
        with pytest.raises(InvalidValueError, match="take_over: kernel_shift") as info:
            est.take_over(IBE(**rec.model_kwargs()), kernel_shift=shift)
        assert info.value.field == "take_over: kernel_shift"
    with pytest.raises(InvalidInputError, match="take_over: kernel_shift"):
        est.take_over(IBE(**rec.model_kwargs()), kernel_shift="wide")
    assert est.frame == -1 and est.x_next is None  # refused before anything changed
