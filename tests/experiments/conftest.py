"""Fixtures of the grid tests."""

import pytest
from runs import WarmScripts


@pytest.fixture(scope="module")
def scripts():
    """One warm interpreter for a module's benchmark.py runs (`runs.WarmScripts`): each run is
    still the script file as ``__main__`` in a process of its own, without paying the imports."""
    warm = WarmScripts()
    yield warm
    warm.close()
