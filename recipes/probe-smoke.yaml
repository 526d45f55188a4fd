# Four-point probe smoke test on the simulated lab: three hand-placed poses on three films
# (low, middle and high iodide fraction), then one pose deliberately off its film, which must
# come out skipped, never with a G_ph. Film outlines come from the simulator's truth
# (`sim-truth`, simulation only), not the camera: photoconductivity.yaml finds the films with
# the camera and vision.
name: probe-smoke
description: fourpoint at hand-placed poses on the simulated lab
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
    params: {port: "${lab.marlin}", overtravel_mm: 0.02, surface_z_mm: 1.0}
  meter:
    plugin: keithley2400
    params: {resource: "${lab.keithley}", mode: buffered}
  light:
    plugin: led-board
    params: {port: "${lab.leds}"}
effector:
  plugin: fourpoint
  devices: {motion: motion, meter: meter, light: light}
  params: {v_start: -40, v_stop: 40, points: 40, touch: onset}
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
