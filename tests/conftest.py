"""Shared test set-up.

The suite runs against the *installed* robcal (the wheel, see README/.ci/run); the check below
fails loudly if the source folders were picked up by accident instead.
"""

from __future__ import annotations

import os
import threading

import pytest

import robcal


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under pytest-xdist (``-n``, as .ci/run runs the suite): the tests that share a
    module-scoped fixture (one dry-run several tests assert on) go to one worker, so the fixture
    runs once (``--dist loadgroup``); and the slow tests are handed out first, so no worker is
    left with a long end-to-end run at the end. Without xdist nothing changes."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        defs = info.name2fixturedefs.values() if info is not None else ()
        if any(d[-1].scope == "module" for d in defs if d) and not item.get_closest_marker("xdist_group"):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))
    items.sort(key=lambda it: it.get_closest_marker("slow") is None)  # stable: file order kept


def pytest_configure(config: pytest.Config) -> None:
    worker, count = os.environ.get("PYTEST_XDIST_WORKER"), os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if worker and count and worker.startswith("gw") and worker[2:].isdigit():
        # each pytest-xdist worker's UR mocks on their own 127.0.0.N (mocks/ur_controller)
        i, n = int(worker[2:]), max(1, int(count))
        lo = 2 + i * 253 // n
        os.environ.setdefault("ROBCAL_MOCK_UR_HOSTS", f"{lo}-{1 + (i + 1) * 253 // n}")
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    where = os.path.abspath(robcal.__file__)
    installed = "site-packages" in where.split(os.sep)
    dev_tree = where.startswith(os.path.join(here, ".dev") + os.sep)  # scripts/dev-env, on purpose
    if where.startswith(here + os.sep) and not (installed or dev_tree):
        raise pytest.UsageError(
            f"robcal imported from the source tree ({where}); install it (pip install .) and run "
            "the tests against the install (scripts/test), or use scripts/dev-env"
        )


@pytest.fixture(autouse=True)
def no_leaked_threads():
    """Every test must stop the threads it starts (mock servers, RSI loops)."""
    before = set(threading.enumerate())
    yield
    deadline = 30.0  # a poll, not a bound: stopping threads of a loaded machine may take a while
    import time

    t0 = time.monotonic()
    while time.monotonic() - t0 < deadline:
        extra = [t for t in threading.enumerate() if t not in before and t.is_alive() and not t.daemon]
        if not extra:
            return
        time.sleep(0.05)
    pytest.fail(f"test leaked threads: {[t.name for t in extra]}")


@pytest.fixture
def shared_dir() -> str:
    """../shared beside the checkout (the paper, the references)."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = os.path.join(os.path.dirname(here), "shared")
    if not os.path.isdir(path):
        pytest.skip("../shared not present")
    return path
