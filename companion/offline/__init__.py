"""The offline side: training and evaluating against the bundled simulator, far faster than
real time, and the paper's Section 5 experiments.

- ``flight``: one simulated swarm episode through ``companion.core.step``.
- ``train`` (FRL, central, independent; ``federation``: rounds through a real fedserver),
  ``train_log`` (updates.csv and TensorBoard), ``evaluate`` (unseen maps, baselines),
  ``envs`` (a PettingZoo/Gymnasium view of the task), ``ppo_reference`` (the per-agent
  loop the benchmarks compare against).
- ``experiment`` (sweeps over runs x seeds in worker processes or on Ray: what each
  sweeps in ``experiment_settings``, running the runs in ``experiment_runs``, tables
  and figures in ``experiment_outputs``) and ``plots``.

May import ``companion.core``, ``sim_vehicle``, ``fedserver``, ``swarm_common`` and
``missions``; not ``companion.onboard``.
"""
