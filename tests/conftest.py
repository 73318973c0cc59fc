from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The ``shared/`` folder beside the checkout (test vectors, paper)."""
    for candidate in (ROOT.parent / "shared", ROOT / "shared"):
        if (candidate / "vectors").is_dir():
            return candidate
    pytest.skip("shared/vectors not found beside the checkout")
