# A small, fast mission for the demo and the tests: a 60 m box, two towers, short episodes.
name: quick
description: Small fast search for demos and tests.
area:
  box: {east: [-30.0, 30.0], north: [-30.0, 30.0]}
  altitude: {min: 5.0, max: 25.0}
swarm:
  n_uavs: 3
  spacing: 6.0
  min_source_distance: 15.0
  start_altitude: 10.0
world:
  terrain: {n_hills: 3, max_height: 4.0, hill_sigma: [6.0, 12.0]}
  obstacles: {count: 2, radius: 1.0, source_clearance: 5.0}
  sources:
    - {position: null, height: 10.0}
  plume: {model: isotropic, length_scale: 10.0}
  map_change_period: 10
sensors:
  noise_variance: 0.05
  noise_reference_distance: 15.0
episode:
  max_steps: 40
  speed: 2.0
  success_threshold: 3.0
