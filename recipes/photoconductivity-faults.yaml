# The default recipe (photoconductivity.yaml) with the simulator's faults on at modest rates:
# corrupted bytes on the motion controller's and the LED board's lines (both ways), one lost
# source-meter answer (a timeout), one USB disconnect of the motion controller, and one
# shorted contact (every reading at the compliance). The run completes; every pose ends up
# measured, flagged or skipped, with its reason in the store and tallied in summary.json
# ("reasons"). Each fault that acted is in the truth log (events.jsonl, kind "fault").
name: photoconductivity-faults
description: The default photoconductivity recipe under injected device faults (simulated)
seed: 0
clock:
  simulated: true
  time_scale: 1000
devices:
  lab:
    plugin: sim-lab
    params:
      seed: 0
      truth_maps: false
      bench: realistic
      faults:
        seed: 13
        rates:
          marlin: {corrupt: 0.004}
          leds: {corrupt: 0.01, direction: from_device}
        events:
          # Triggered by the device's Nth line or message, so that they act early enough
          # for a small slide too. The source meter hears about 20 messages per contact (15
          # on open): message 17 is the first contact's touchdown check, and the reading run
          # from message 243 is a later contact's dark sweep (after its touchdown check and
          # its contact check). The counts move with the motion's commands (the Marlin's
          # 120th line, the disconnect, comes where it comes): re-check them when those
          # change (tests/soak/test_faults.py).
          - {device: marlin, kind: corrupt, on_command: 40, direction: from_device}
          - {device: keithley, kind: timeout, on_command: 17}
          - {device: marlin, kind: disconnect, on_command: 120, duration_s: 2}
          - {device: keithley, kind: compliance, on_command: 243}
  camera:
    plugin: sim-camera
    params: {address: "${lab.camera}"}
  motion:
    plugin: marlin
    params: {port: "${lab.marlin}", surface_z_mm: 1.0, home_on_open: true}
  meter:
    plugin: keithley2400
    params: {resource: "${lab.keithley}", mode: buffered}
  light:
    plugin: led-board
    params: {port: "${lab.leds}"}
effector:
  plugin: fourpoint
  devices: {motion: motion, meter: meter, light: light}
  params: {v_start: -40, v_stop: 40, points: 40}
layout:
  # 5 x 7 drops at 10 mm pitch around the slide centre (60, 45) mm, iodide fraction x
  # running from 0 (MAPbBr3) to 1 (MAPbI3) along the array.
  grid: {rows: 5, cols: 7, pitch_mm: 10, origin_mm: [30, 25]}
  metadata:
    composition: {linspace: [0, 1]}
pipeline:
  - {stage: capture, devices: {camera: camera}}
  - {stage: rectify, params: {calibration: simulated-bench}}
  - {stage: segment}
  - {stage: predict_poses, params: {k: 3}}
  - {stage: plan, devices: {motion: motion}, params: {metric: time}}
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
