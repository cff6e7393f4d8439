"""The whole suite runs in a private network namespace where it can make one (root).

The real ArduCopter SITL (../shared/sitl) binds its TCP servers on every interface
(0.0.0.0). In a network namespace of its own, with only loopback up, nothing outside this
test run can reach it and no other run's ports collide with it. The namespace is made once,
in ``pytest_configure``, before any test starts a thread or a server, so that every server,
client, thread and child process of the session lives in the same one. Everything the suite
does is on loopback, so nothing else changes.

Where no namespace can be made (not root, no ``ip``), the suite runs as before and the
tests that need the SITL are skipped with that reason (``tests/sitl/sitlhelpers.py``).
``FRL_TEST_NETNS=0`` keeps the host's namespace.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import shutil
import subprocess

import pytest

CLONE_NEWNET = 0x40000000


def _private_loopback_namespace() -> str | None:
    """Enter a new network namespace with ``lo`` up; None on success, else why not."""
    if os.environ.get("FRL_TEST_NETNS", "1") == "0":
        return "FRL_TEST_NETNS=0 keeps the host's network namespace"
    if os.environ.get("FRL_TEST_NETNS_ACTIVE") == "1":
        return None  # a parent pytest (or the CI script) made it already
    if os.geteuid() != 0:
        return "a private network namespace needs root (unshare CLONE_NEWNET)"
    ip = shutil.which("ip")
    if ip is None:
        return "no `ip` command to bring loopback up in a private network namespace"
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if libc.unshare(CLONE_NEWNET) != 0:
        return f"unshare(CLONE_NEWNET) failed: {os.strerror(ctypes.get_errno())}"
    subprocess.run([ip, "link", "set", "lo", "up"], check=True)
    os.environ["FRL_TEST_NETNS_ACTIVE"] = "1"
    return None


def pytest_configure(config: pytest.Config) -> None:
    # Read by tests/sitl/sitlhelpers.py: empty when the session runs in its private
    # network namespace, else the reason it does not.
    os.environ["FRL_TEST_NETNS_WHY_NOT"] = _private_loopback_namespace() or ""
