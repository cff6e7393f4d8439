"""The on-board program: what runs on the companion computer beside the flight controller.

- ``agent``: the live loop (decisions on vehicle time, the setpoint thread, the safety
  guards, the end action).
- ``link`` (pymavlink) and ``link_mavsdk`` (MAVSDK 4.x): the two ``VehicleLink`` backends,
  the only modules that see MAVLink messages; ``autopilot_fence`` writes the mission's
  fence into the autopilot's own geofence and reads it back.
- ``swarm_link``: positions and velocities shared between companions (ADSB_VEHICLE).
- ``virtual_gas``: the mission's plume sampled at the reported position, for autopilots
  without a gas sensor.
- ``learner`` (PPO beside the loop, federation through ``fedserver.client``) and
  ``learner_process`` (the learner's own process).

May import ``companion.core``, ``swarm_common``, ``missions`` and ``fedserver.client``;
never ``sim_vehicle`` or ``companion.offline`` (a companion computer installs nothing it
does not fly with).
"""
