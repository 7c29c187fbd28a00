"""Suite-wide test settings."""

import pytest
import torch
from runs import WarmScripts, shared_scripts


@pytest.fixture(autouse=True)
def one_torch_thread():
    """One intra-op torch thread: the test models are tiny, and on a shared 2-core machine two
    contended threads run about 10x slower than one."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def scripts() -> WarmScripts:
    """The warm interpreter of this test process (`runs.shared_scripts`): each script run forked
    from it is still the script file as ``__main__`` in a process of its own, without paying the
    imports."""
    return shared_scripts()


# The longest files, longest first (each runs whole on one pytest-xdist process, `--dist loadfile`):
# started first, they overlap each other and the many short files fill in around them, so the two
# processes finish together. A scheduling hint only: a file not listed starts later, nothing else.
LONGEST_FIRST = (
    "tests/e2e/test_stops.py",
    "tests/e2e/test_exact_resume.py",
    "tests/experiments/test_grid.py",
    "tests/e2e/test_continual_train.py",
)


def pytest_collection_modifyitems(config, items):
    """Listed files first, then files with slow tests, then the rest; file order kept otherwise."""
    root = config.rootpath

    def rank(item) -> tuple[int, int]:
        path = item.path.relative_to(root).as_posix()
        if path in LONGEST_FIRST:
            return (0, LONGEST_FIRST.index(path))
        return (1, 0) if item.get_closest_marker("slow") else (2, 0)

    items.sort(key=rank)  # stable: the collection order within each rank
