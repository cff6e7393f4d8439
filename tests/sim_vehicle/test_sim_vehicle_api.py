"""The package's public names, the layering rule that keeps it free of torch, and the
size of its modules."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
import types
from pathlib import Path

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


def test_the_split_modules_keep_the_names_others_import() -> None:
    # Issue 14 split autopilot.py and mavlink.py by concern; code outside sim_vehicle
    # (bench, companion's tests, the SITL conformance) imports these from the old paths.
    autopilot = importlib.import_module("sim_vehicle.autopilot")
    mavlink = importlib.import_module("sim_vehicle.mavlink")
    from_autopilot = (
        "CHANNELS",
        "PROFILES",
        "REAL32",
        "STREAMABLE",
        "Autopilot",
        "AutopilotConfig",
        "Flavour",
        "Message",
        "default_parameters",
        "px4_custom_mode",
        *autopilot.__all__,
    )
    from_mavlink = ("SIM_CMD_RESET", "free_base", *mavlink.__all__)

    missing = [f"autopilot.{n}" for n in from_autopilot if not hasattr(autopilot, n)]
    missing += [f"mavlink.{n}" for n in from_mavlink if not hasattr(mavlink, n)]

    assert missing == []


def test_no_module_over_800_lines_and_no_function_over_80() -> None:
    # Issue 14, item 7: small modules with one job, short functions.
    package = Path(sim_vehicle.__file__).parent
    too_long = []
    for path in sorted(package.glob("*.py")):
        text = path.read_text()
        if text.count("\n") > 800:
            too_long.append(path.name)
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                assert node.end_lineno is not None
                if node.end_lineno - node.lineno + 1 > 80:
                    too_long.append(f"{path.name}:{node.name}")

    assert too_long == []
