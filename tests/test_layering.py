"""Imports point down as docs/architecture.md draws them (import-linter contracts in
pyproject.toml), the world model and the federation server never load torch, and the
on-board program never loads the simulator."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

ONBOARD_MODULES = (
    "companion.onboard.agent",
    "companion.onboard.link",
    "companion.onboard.link_mavsdk",
    "companion.onboard.virtual_gas",
    "companion.onboard.swarm_link",
)
"""What a companion computer imports to fly (issue 14: it needs no simulator code)."""


def loaded_roots(imports: str, roots: tuple[str, ...]) -> list[str]:
    """The modules under ``roots`` that a fresh interpreter holds after ``imports``."""
    code = (
        f"import sys, {imports}\n"
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {roots!r})\n"
        "print(','.join(bad))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    return [name for name in proc.stdout.strip().split(",") if name]


def test_import_linter_contracts_are_kept():
    lint = Path(sys.executable).with_name("lint-imports")
    proc = subprocess.run(
        [str(lint), "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "0 broken" in proc.stdout


def test_world_model_and_server_do_not_load_torch_at_run_time():
    loaded = loaded_roots("sim_vehicle, swarm_common, fedserver, missions", ("torch", "companion"))

    assert loaded == []


def test_shared_contract_loads_neither_program():
    loaded = loaded_roots(
        "swarm_common.payload, swarm_common.geodesy, swarm_common.plume, swarm_common.sensors",
        ("torch", "companion", "sim_vehicle", "fedserver"),
    )

    assert loaded == []


def test_onboard_program_does_not_load_the_simulator():
    loaded = loaded_roots(", ".join(ONBOARD_MODULES), ("sim_vehicle",))

    assert loaded == []
