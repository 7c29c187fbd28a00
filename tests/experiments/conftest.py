"""Fixtures of the grid tests."""

import pytest
from runs import WarmScripts, shared_scripts


@pytest.fixture(scope="module")
def scripts() -> WarmScripts:
    """The warm interpreter of this test process for the benchmark.py runs
    (`runs.shared_scripts`): each run is still the script file as ``__main__`` in a process of its
    own, without paying the imports."""
    return shared_scripts()
