"""Shared fixtures: the real data in ../shared/data, skipped with a reason when absent."""

import os
from pathlib import Path

import pytest
from hypothesis import settings

# Under CI (the CI variable set, as .ci/run and the common CI services do) the property tests are
# derandomized: the same tree gives the same run, and a red run is reproducible. Elsewhere they
# draw new examples on every run, which is how they find new failures.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("GEOEXPLORE_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path to ../shared/data; skips the test when it is not beside the checkout."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not found at {SHARED_DATA} (clone with ../shared beside it, "
                    "or set GEOEXPLORE_SHARED_DATA)")
    return SHARED_DATA
