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
  # The swarm's arrival test (near a peer's arrival, a share of the arrival level declares
  # it) is off: at 0.9 it declared UAVs just outside th_succ, 3-8% of every policy's
  # declarations (docs/results.md). The concentration test alone declared none falsely.
  peer_arrival_fraction: 0.0
# Beyond the paper (docs/perception.md): the guided state (wind, a memory of detections and
# the swarm's shared ones, a summary of the swarm's belief over where the source is, and the
# move infotaxis would make on it), the progress reward, training's arrival by the on-board
# test paid only where it is true, and a warm start: the models first imitate infotaxis,
# then PPO trains them at a sixth of the paper's learning rate; the best model of 7
# validations on 20 maps of their own is the one saved. The intermittent plume's recipe:
# on this plume it beat every baseline where the search state (its default before
# 2026-12-22) fell below infotaxis with a shared belief (docs/results.md).
learning:
  state: guided
  reward: progress
  train_arrival: onboard
  arrival_paid: within
  warm_start: infotaxis
  learning_rate: 5.0e-5
  episodes: 300
  guided_belief: shared
  warm_start_episodes: 120
  validation_maps: 20
  validation_period: 50
