"""The package's public names, and the layering rule that keeps it free of torch."""

from __future__ import annotations

import subprocess
import sys
import types

import sim_vehicle


def test_all_lists_exactly_the_public_names() -> None:
    public = {
        name
        for name, value in vars(sim_vehicle).items()
        if not name.startswith("_") and not isinstance(value, types.ModuleType)
    }

    assert set(sim_vehicle.__all__) == public
    assert all(hasattr(sim_vehicle, name) for name in sim_vehicle.__all__)


def test_importing_the_world_model_loads_neither_torch_nor_companion() -> None:
    code = (
        "import sys, sim_vehicle; "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'companion', 'fedserver')]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )

    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)

    assert done.returncode == 0, done.stdout + done.stderr
