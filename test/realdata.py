"""Where the real RGB-D fixtures are, and the skip-unless-CI rule for tests that need them."""

import os
from pathlib import Path

import pytest

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def real_data(relative: str = "") -> Path:
    """Path of a real fixture; skip when absent, except on CI (CI=true) where absence fails."""
    path = REAL / relative
    if not path.exists():
        if os.environ.get("CI") == "true":
            pytest.fail(f"real-data fixture {path} is missing on CI")
        pytest.skip(f"real-data fixture {path} not available")
    return path
