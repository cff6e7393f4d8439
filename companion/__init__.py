"""The UAV's side: the on-board agent, the brain it shares with offline training, and the
offline trainer.

- The brain both paths share (arrays only, no link): ``actions`` (27 setpoints),
  ``perception`` (Algorithms 1 and 2, the arrival test), ``policy`` and ``ppo`` (stacked
  actor-critics, clipped PPO), ``safety`` (separation and obstacle rules), ``step`` (the
  one decision step), ``geofence`` and ``weights`` (safetensors checkpoints).
- The on-board program: ``agent`` (the live loop), ``link`` and ``link_mavsdk`` (MAVLink),
  ``swarm_link`` (positions shared between companions), ``autopilot_fence``, ``onboard``
  and ``learner_process`` (PPO beside the loop), ``virtual_gas``. It imports no simulator
  code (``swarm_common`` holds what it shares with the vehicle).
- The offline side: ``flight`` (one simulated episode), ``train``, ``evaluate``, ``envs``,
  ``experiment``, ``plots``, and ``cli`` for every command.

The import-linter contracts in pyproject.toml keep these layers pointing down.
"""
