import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# ../shared beside the checkout (CI lays a copy there); ROBOSEEK_SHARED overrides
SHARED = Path(os.environ.get("ROBOSEEK_SHARED", ROOT.parent / "shared"))
REFERENCE_ROBOTS = SHARED / "reference" / "robots"


@pytest.fixture(scope="session", autouse=True)
def _isolated_cache(tmp_path_factory):
    """Generated robot files go to a per-session cache, so tests exercise generation."""
    if "ROBOSEEK_CACHE" not in os.environ:
        os.environ["ROBOSEEK_CACHE"] = str(tmp_path_factory.mktemp("roboseek_cache"))
    yield


def require_reference(name: str) -> Path:
    path = REFERENCE_ROBOTS / name
    if not path.exists():
        pytest.skip(f"reference data {path} is absent (the ../shared folder beside the checkout)")
    return path
