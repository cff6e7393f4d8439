"""The brain both programs share: arrays in, arrays out, no link, no simulator, no files
but checkpoints.

- ``actions``: the 27 velocity setpoints (26 directions and stay).
- ``perception``: Algorithm 1 (the state) and Algorithm 2 (the reward), the on-board
  arrival test.
- ``policy`` and ``ppo``: stacked actor-critics (one per UAV, batch-first) and clipped PPO
  with GAE and CleanRL-named diagnostics.
- ``safety``: the separation and obstacle rules; ``geofence``: the companion's own fence as
  pure functions of position and velocity.
- ``step``: the one decision step that the offline episode (N UAVs) and the live agent
  (one UAV) both call: perception config, safety rules, the learner's reward, the
  gradient baseline, ``make_policy`` / ``load_policy``.
- ``weights``: safetensors checkpoints (never pickle).

May import ``missions``, ``swarm_common``, numpy and torch; never ``companion.onboard``,
``companion.offline``, MAVLink or the simulator (import-linter contracts in pyproject.toml).
"""
