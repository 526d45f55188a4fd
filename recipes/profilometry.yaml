# Profilometry smoke test on the simulated lab: the thickness profile along the contact at the
# same hand-placed poses as probe-smoke.yaml, plus the same deliberately off-film pose (it
# must come out skipped). Film outlines come from the simulator's truth (`sim-truth`,
# simulation only), not the camera: photoconductivity.yaml finds the films with vision.
name: profilometry
description: profilometer at hand-placed poses on the simulated lab
seed: 0
clock:
  simulated: true
  time_scale: 1000
devices:
  lab:
    plugin: sim-lab
    params: {seed: 0, truth_maps: false, bench: realistic}
  motion:
    plugin: marlin
    params: {port: "${lab.marlin}", surface_z_mm: 1.0}
  gauge:
    plugin: profilometer-gauge
    params: {port: "${lab.profilometer}", scan_speed_mm_s: 5}
effector:
  plugin: profilometer
  devices: {motion: motion, gauge: gauge}
  params: {contact_mm: 4.5, scan_mm: 12, points: 241}
pipeline:
  - stage: hand-poses
    devices: {lab: lab}
    params:
      films: sim-truth
      poses:
        - {film: A1, dx_mm: 0.0, dy_mm: 0.0, theta_deg: 10}
        - {film: C4, dx_mm: 0.3, dy_mm: -0.2, theta_deg: 25}
        - {film: E7, dx_mm: -0.2, dy_mm: 0.3, theta_deg: 40}
        - {film: E7, dx_mm: 0.0, dy_mm: 5.5, theta_deg: 0}   # off the film: skipped
  - stage: measure
output:
  dir: runs
