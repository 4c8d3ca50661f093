"""Shared test settings: the suite runs on 2 xdist workers, one test file per worker at a time
(pyproject's addopts), and the tests that start a local Ray instance take turns.

Two local Ray instances on one machine can pick the same ports (ray-project/ray#53906), so a
test marked ``ray`` (or a fixture that keeps Ray up for a module) holds an exclusive lock on a
file every worker of the session sees. The lock is re-entrant within a process: a module's Ray
fixture and its tests may both ask for it.
"""

from __future__ import annotations

import fcntl
from contextlib import contextmanager

import pytest

_held = {"file": None, "depth": 0}


@pytest.fixture(scope="session")
def ray_exclusive(tmp_path_factory):
    """A context manager that holds the session's Ray lock (shared by every xdist worker)."""
    # Each worker's basetemp is <session>/popen-gwN; without xdist it is <session> itself.
    base = tmp_path_factory.getbasetemp()
    path = (base.parent if base.name.startswith("popen-gw") else base) / "ray.lock"

    @contextmanager
    def hold():
        if _held["depth"] == 0:
            _held["file"] = open(path, "w")
            fcntl.flock(_held["file"], fcntl.LOCK_EX)
        _held["depth"] += 1
        try:
            yield
        finally:
            _held["depth"] -= 1
            if _held["depth"] == 0:
                fcntl.flock(_held["file"], fcntl.LOCK_UN)
                _held["file"].close()
                _held["file"] = None

    return hold


@pytest.fixture(autouse=True)
def _ray_turn(request):
    """Tests marked ``ray`` run while holding the session's Ray lock."""
    if request.node.get_closest_marker("ray") is None:
        yield
        return
    with request.getfixturevalue("ray_exclusive")():
        yield
