# The paper's area with a wind-driven Gaussian plume in place of the isotropic field: the
# gas is carried east, so UAVs upwind of the leak sense little and must find the plume.
name: wind_plume
description: Gas-source search in a Gaussian plume carried east by a 2 m/s wind.
area:
  box: {east: [-50.0, 50.0], north: [-50.0, 50.0]}
  altitude: {min: 5.0, max: 40.0}
swarm:
  n_uavs: 3
  min_source_distance: 25.0
world:
  obstacles: {count: 6}
  sources:
    - {position: [-20.0, 0.0], height: 12.0, strength: 1.0}
  plume:
    model: gaussian
    wind: [2.0, 0.0]
    sigma_growth: [0.25, 0.15]
    sigma_initial: 2.0
    upwind_decay: 4.0
sensors:
  noise_variance: 0.1
episode:
  max_steps: 120
  # The swarm's arrival test: near a peer's arrival, 0.9 of the arrival level declares it
  # (docs/perception.md; measured in docs/results.md).
  peer_arrival_fraction: 0.9
# Beyond the paper (docs/perception.md): the search state (wind, a memory of detections, the
# swarm's shared ones), the progress reward, and training's arrival by the on-board test.
learning:
  state: search
  reward: progress
  train_arrival: onboard
