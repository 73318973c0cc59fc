import errno
import os
import stat
from pathlib import Path

# One BLAS thread per test process: with ``-n auto`` (pytest-xdist) each core runs a test,
# and threaded BLAS on top would oversubscribe the cores. Set before the workers start, so
# they inherit it; a value the user set wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from estimators.experiments.episode import frame_periods  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

#: Test data kept in the repository (see ``tests/data/README.md``).
DATA_DIR = Path(__file__).resolve().parent / "data"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """``tests/data/``: the test vectors, kept in the repository."""
    return DATA_DIR


@pytest.fixture(scope="session")
def paper_vector() -> dict[str, np.ndarray]:
    """One frame of the paper's scene, computed independently (``tests/data/README.md``).

    A dict of read-only arrays, keyed as in the file, shared by the whole session.
    """
    with np.load(DATA_DIR / "paper_scene_frame0.npz", allow_pickle=False) as f:
        vector = {k: f[k] for k in f.files}
    for v in vector.values():
        v.setflags(write=False)
    return vector


@pytest.fixture
def device_node(tmp_path):
    """``device_node(name, major=1, minor=3)``: a character device node made in ``tmp_path``
    (1, 3 are /dev/null's numbers, 1, 7 /dev/full's). Tests of refused targets use such a node
    and never a link to a real device: a regression would then replace the node in
    ``tmp_path``, not the machine's /dev/full. Skips where this process may not make nodes
    (it needs CAP_MKNOD: root, outside a user namespace)."""

    def make(name: str = "device", major: int = 1, minor: int = 3) -> Path:
        path = tmp_path / name
        try:
            os.mknod(path, stat.S_IFCHR | 0o600, os.makedev(major, minor))
        except OSError as exc:
            if exc.errno in (errno.EPERM, errno.EACCES):
                pytest.skip(f"cannot make a device node here: {exc.strerror}")
            raise
        return path

    return make


def random_episode(env, seed: int, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``count`` (image, the period's inputs) pairs of an episode from ``env.reset(seed=seed)``
    under small random actions (:func:`estimators.experiments.episode.frame_periods`, its
    draws from ``default_rng(seed)``); the episode must not end first."""
    out = frame_periods(env, seed, count, np.random.default_rng(seed))
    assert len(out) == count, f"the episode ended after {len(out)} of {count} frames"
    return out


@pytest.fixture
def episode_frames():
    """:func:`random_episode`, for the tests that run estimators on an env's own frames."""
    return random_episode
