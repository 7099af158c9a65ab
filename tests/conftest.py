"""Shared test settings: the data cache of a test session is its own, so the suite neither reads
nor fills the user's ~/.cache/koopoc; ``-m "not slow"`` (``make test-fast``) leaves out the
end-to-end runs marked slow."""
import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def session_data_cache(tmp_path_factory):
    """KOOPOC_CACHE for the whole session (unless the caller set one)."""
    if os.environ.get("KOOPOC_CACHE"):
        yield os.environ["KOOPOC_CACHE"]
        return
    folder = tmp_path_factory.mktemp("koopoc-cache")
    os.environ["KOOPOC_CACHE"] = str(folder)
    try:
        yield str(folder)
    finally:
        os.environ.pop("KOOPOC_CACHE", None)
