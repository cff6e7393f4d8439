# The paper's setting with none of our additions: paper_gas_search with the separation and
# obstacle rules off (the paper has neither). Use it to reproduce the paper's numbers; every
# other bundled mission and command flies with the rules on.
name: paper_bare
description: The paper's gas-source search exactly, without our safety rules (separation, obstacle).
area:
  origin: {lat: 36.3725, lon: 127.3620, alt: 60.0}
  box: {east: [-50.0, 50.0], north: [-50.0, 50.0]}
  altitude: {min: 5.0, max: 40.0}
swarm:
  n_uavs: 3
  spacing: 8.0
  min_source_distance: 30.0
  start_altitude: 12.0
  uav_radius: 0.5
world:
  terrain: {n_hills: 6, max_height: 8.0, hill_sigma: [8.0, 20.0]}
  obstacles: {count: 8, radius: 1.0, source_clearance: 6.0, start_clearance: 4.0}
  sources:
    - {position: null, height: 12.0, strength: 1.0}
  plume: {model: isotropic, length_scale: 15.0}
  map_change_period: 20
sensors:
  layout: edges12
  body_radius: 0.5
  noise_variance: 0.1
  noise_units: body_spread
episode:
  max_steps: 100
  decision_period: 1.0
  speed: 2.0
  success_threshold: 3.0
learning:
  state: paper
  actor_hidden: [256, 256, 256]
  critic_hidden: [256, 256, 256]
  learning_rate: 0.0003
  horizon: 20
  minibatch_size: 5
  epochs: 4
  gamma: 0.99
  gae_lambda: 0.95
  clip_coef: 0.2
  vf_coef: 0.5
federation:
  round_period: 1
  participation_ratio: 1.0
  strategy: fedavg
safety:
  separation_rule: false
  obstacle_rule: false
