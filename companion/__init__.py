"""The UAV's side, in three rooms (each a sub-package whose docstring says what it holds):

- ``companion.core``: the brain both programs share (arrays only, no link): actions,
  perception, policy, PPO, safety rules, the geofence, the one decision step, checkpoints.
- ``companion.onboard``: the on-board program (the live loop, the MAVLink links, the
  on-board learner); it imports no simulator code.
- ``companion.offline``: training, evaluation, experiments and plots against the bundled
  simulator.

``companion.cli`` is every command. The import-linter contracts in pyproject.toml keep the
rooms pointing down: cli, then offline | onboard, then core.
"""
