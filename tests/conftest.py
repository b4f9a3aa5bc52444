"""Suite-wide set-up: compile the estimator's numba kernels once, in this process, before
any test starts a controller process. On a fresh checkout the first compile takes tens of
seconds and writes numba's on-disk cache beside the sources; every later process (HIL
controllers, simulators, campaign workers) then loads the kernels in tens of ms, so no
test's start-up deadline pays for compilation.

Every test also gets the root logger back as it found it: an in-process `tt1d run` or
`tt1d hil` (`setup_logging`) binds a handler to that test's captured stderr, which pytest
closes afterwards; left in place, every later record anywhere in the process (a library's
reader thread included) fails to print and prints a traceback instead."""

from __future__ import annotations

import logging

import pytest

from firmware_py.core.estimator import warm_up


def pytest_sessionstart(session):
    warm_up()


@pytest.fixture(autouse=True)
def _restore_root_logger():
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
            h.close()
    for h in handlers:
        if h not in root.handlers:
            root.addHandler(h)
    root.setLevel(level)
