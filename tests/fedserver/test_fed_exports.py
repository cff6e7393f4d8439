"""The public API is what ``__all__`` says, and fedserver stays free of torch and companion."""

from __future__ import annotations

import subprocess
import sys

import fedserver


def test_all_names_exist() -> None:
    for name in fedserver.__all__:
        assert hasattr(fedserver, name), name


def test_public_names_are_exported() -> None:
    # Submodules become package attributes once anything imports them.
    modules = {"channel", "codec", "errors", "inbox", "strategy", "weights", "wire"}
    modules |= {"store", "rounds", "app", "api", "cli", "local", "client"}
    public = {n for n in vars(fedserver) if not n.startswith("_")} - modules

    assert public == set(fedserver.__all__)


def test_errors_are_value_errors() -> None:
    names = (
        "IncompatibleUpdate",
        "MalformedWeights",
        "StaleUpdate",
        "ConflictingUpload",
        "ChecksumMismatch",
        "TooStale",
        "UnknownBaseVersion",
        "NotSelected",
        "UpdateOutOfBounds",
        "BodyTooLarge",
        "OutOfRange",
    )
    for name in names:
        error = getattr(fedserver, name)
        assert issubclass(error, fedserver.FederationError)
        assert issubclass(error, ValueError)
        assert name in (fedserver.__doc__ or "")


def test_import_pulls_in_neither_torch_nor_companion_nor_sim_vehicle() -> None:
    code = (
        "import sys, fedserver; "
        "bad = sorted(m for m in sys.modules "
        "if m.split('.')[0] in {'torch', 'companion', 'sim_vehicle'}); "
        "print(bad); sys.exit(1 if bad else 0)"
    )

    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)

    assert done.returncode == 0, done.stdout + done.stderr
