# The paper's procedure on the simulated lab, started in-process: capture the slide, rectify
# it to the robot frame with a calibration made from the simulator's fixtures, segment the
# 35 films and name them by the layout, predict 3 contact poses per film with the default
# SDCNN, plan the path on modelled travel time, check where the slide lies with a second look
# through the bed camera (register: about 0 here, the slide is imaged where it is probed), then
# measure every pose with the four-point probe (-40 V to +40 V, 40 points, dark and lit,
# buffered sweeps). Everything streams to run.rrd (Rerun) and is committed to the run's store
# as it happens.
name: photoconductivity
description: Four-point photoconductivity map of a drop-cast MAPb(Br1-xIx)3 gradient (simulated)
seed: 0
clock:
  simulated: true
  time_scale: 1000
devices:
  lab:
    plugin: sim-lab
    params: {seed: 0, truth_maps: false, bench: realistic}
  camera:
    plugin: sim-camera
    params: {address: "${lab.camera}"}
  bed_camera:
    plugin: sim-camera
    params: {address: "${lab.bed_camera}"}
  motion:
    plugin: marlin
    params: {port: "${lab.marlin}", surface_z_mm: 1.0, home_on_open: true, overtravel_mm: 0.02,
             hop_mm: 0.3}
  meter:
    plugin: keithley2400
    params: {resource: "${lab.keithley}", mode: buffered}
  light:
    plugin: led-board
    params: {port: "${lab.leds}"}
effector:
  plugin: fourpoint
  devices: {motion: motion, meter: meter, light: light}
  # Each touchdown finds the surface by current onset, from a touch-off map of the slide
  # tracked as it drifts (docs/motion.md, "Height tracking"), and is checked before the sweeps
  # (a poor contact is pressed further, then re-seated: 0.035 mm more than the touchdown's
  # own 0.02 mm press past first current, so the overtravel stays within 0.10 mm); the LEDs'
  # intensity is tracked on a reference contact per slide and G_ph is corrected for it
  # (docs/instruments.md, "Contact check" and "LED drift").
  params: {v_start: -40, v_stop: 40, points: 40, touch: onset, height_map_points: 4,
           contact_check: true, press_mm: 0.035, drift_reference: true}
layout:
  # 5 x 7 drops at 10 mm pitch around the slide centre (60, 45) mm, iodide fraction x
  # running from 0 (MAPbBr3) to 1 (MAPbI3) along the array.
  grid: {rows: 5, cols: 7, pitch_mm: 10, origin_mm: [30, 25]}
  metadata:
    composition: {linspace: [0, 1]}
pipeline:
  - {stage: capture, devices: {camera: camera}}
  # No manual step: the bed camera sights the probe tips and a fiducial plate; the fit
  # (docs/calibration.md) gives rectify its camera map and the motion device its arm model.
  - {stage: calibrate, devices: {camera: bed_camera, motion: motion}}
  - {stage: rectify, params: {calibration: auto}}
  - {stage: segment}
  # Lines within [2, 42] deg: a yaw zero error (up to 1 deg) shifts the lines the yaw axis
  # reaches, and registration turns a slide's lines by its exchange (up to 1 deg); every bench
  # must reach every planned line.
  - {stage: predict_poses, params: {k: 3, options: {yaw_min_deg: 2.0, yaw_max_deg: 42.0}}}
  - {stage: plan, devices: {motion: motion}, params: {metric: time}}
  - {stage: register, devices: {camera: bed_camera}, params: {calibration: auto}}
  - {stage: measure}
stream:
  sinks:
    - plugin: rerun
      params:
        x_array: voltage
        value_field: g_ph_S
        trend_key: composition
        differences: {i_photo: [i_light, i_dark]}
analysis:
  # Per film: a Gaussian-interpolated G_ph map, median and spread, a non-uniformity flag;
  # per slide: G_ph against composition. Computed as each film completes (docs/analysis.md).
  - {plugin: film-maps, params: {value_field: g_ph_S, trend_key: composition}}
output:
  dir: runs
