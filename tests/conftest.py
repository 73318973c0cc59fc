from pathlib import Path

import numpy as np
import pytest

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
