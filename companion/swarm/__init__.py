"""``companion swarm``: the live system as one run, and what watches it.

- ``run``: the orchestrator (``SwarmRun``): a fedserver, the simulator (or given
  autopilots) and one ``companion fly --control stdio`` process per UAV; episodes, world
  resets, restarts of what dies, Ctrl-C, resuming, the results;
- ``children`` (how each process is started, the ground link for resets) and ``procs``
  (``Child``: one restartable process, JSON lines in and out);
- ``state`` (``SwarmState``: what the processes said, under one lock) and ``status`` (the
  JSON document the page, the terminal view and ``GET /api/status`` show);
- ``page`` and ``serve`` (the ground-station page on loopback), ``view`` (the terminal
  view), ``plots`` (the map of the run).

Above ``companion.offline`` and ``companion.onboard``, below ``companion.cli``; it may
import ``sim_vehicle`` and ``fedserver`` (it runs them), but a companion computer never
imports it.
"""
