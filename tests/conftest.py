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


def pytest_collection_modifyitems(config, items):
    """The 20-seed scripted solutions (``seeds20``: about 15 minutes together on 2 cores) would take
    the suite past its 20-minute budget; every task keeps a one-seed scripted test in the suite, and
    ``ROBOSEEK_FULL=1`` (``make test-full``) runs the 20 seeds too."""
    if os.environ.get("ROBOSEEK_FULL") == "1":
        return
    skip = pytest.mark.skip(reason="a task's scripted solution over 20 seeds (3-10 min); run with ROBOSEEK_FULL=1 "
                                   "(make test-full); the task's one-seed scripted test runs in the suite")
    for item in items:
        if "seeds20" in item.keywords:
            item.add_marker(skip)
