# A turbulent, intermittent plume in a wandering wind: the sensors mostly read nothing and
# now and then count a hit (docs/plume.md), the plume swings with the wind, and the leak
# is anywhere in the area. Gradient following has almost nothing to follow here.
name: intermittent_plume
description: Gas-source search in an intermittent turbulent plume carried by a wandering 2 m/s wind.
area:
  box: {east: [-50.0, 50.0], north: [-50.0, 50.0]}
  altitude: {min: 5.0, max: 40.0}
swarm:
  n_uavs: 3
  min_source_distance: 25.0
world:
  # A new map (towers, the source anywhere) every episode: with 20 episodes on one map the
  # policy learned where that map's source was, not a search (docs/results.md).
  map_change_period: 1
  obstacles: {count: 6}
  sources:
    - {position: null, height: 12.0, strength: 1.0}
  plume:
    model: intermittent
    wind: [2.0, 0.0]
    wind_direction_std_deg: 10.0
    wind_direction_tau_s: 60.0
    gust_std: 0.3
    gust_tau_s: 5.0
    diffusivity: 2.0
    lifetime_s: 100.0
    hit_rate: 100.0
    sample_time_s: 1.0
sensors:
  noise_variance: 0.1
episode:
  max_steps: 150
  # Arrival by the likelihood test alone: declared where the swarm's hits and misses (each
  # UAV's last 30 readings, shared in flight as GAS_READ) place the source within 0.9
  # th_succ with probability 0.9. The concentration test (and the swarm's, built on it)
  # misses most UAVs that come within th_succ across the wind or below the source, and a
  # single reading reaches its level by chance 3-4 m away (docs/perception.md).
  concentration_arrival: false
  peer_arrival_fraction: 0.0
  arrival_likelihood: 0.9
  arrival_likelihood_readings: swarm
  # The last metres follow that test's posterior (its 1 m grid), for every policy: where it
  # is sure, a UAV that counted a hit lately flies toward the source it places. Infotaxis
  # with a shared belief: 87.8% -> 98.9% on 30 unseen maps (docs/results.md).
  likelihood_approach: true
# Beyond the paper (docs/perception.md): the guided state (the search state's wind, memory
# of detections and the swarm's shared ones, a summary of the UAV's belief over where the
# source is, and the move its own infotaxis would make), the progress reward, training's
# arrival by the on-board test paid only where it is true, and a warm start: the models
# first imitate infotaxis, then PPO trains them, at a sixth of the paper's learning rate
# (at 3e-4 the warm-started policy fell apart; docs/results.md).
learning:
  state: guided
  reward: progress
  train_arrival: onboard
  arrival_paid: within
  warm_start: infotaxis
  learning_rate: 5.0e-5
  episodes: 300
  # One belief for the swarm: every UAV's readings, shared in flight over the swarm link
  # (GAS_READ); the warm start on 120 infotaxis episodes; and the best model of 7
  # validations on 20 maps of their own (docs/results.md).
  guided_belief: shared
  warm_start_episodes: 120
  validation_maps: 20
  validation_period: 50
