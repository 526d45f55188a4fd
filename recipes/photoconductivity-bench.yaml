# The default procedure on a real bench. Every value marked PLACEHOLDER must be replaced with
# this bench's own before the first run; `labflow check` passes as shipped, but the run stops
# with one line naming the first device it cannot reach. Bring the bench up in this order
# (docs/motion.md, docs/instruments.md, docs/calibration.md):
#   1. motion: `labflow motion PORT home`, then `jog` to a film and note the surface height
#      (roughly: the run touches off over each slide by current onset and tracks it);
#   2. calibration: photograph the checkerboard, jog the probe tip onto ~15 marks, then
#      `labflow calibrate --boards boards/ --pairs points.yaml --out bench.json`;
#   3. the source meter's VISA resource (on its front panel or from the GPIB/LAN adapter) and
#      the LED board's serial port;
#   4. `labflow run recipes/photoconductivity-bench.yaml --dry-run`, then a real run.
# Slides are placed by a person: put one under the camera before starting.
name: photoconductivity-bench
description: Four-point photoconductivity map of a drop-cast film array, on a real bench
seed: 0
clock:
  simulated: false
devices:
  camera:
    plugin: opencv-camera
    # PLACEHOLDER: device index (0, 1, ...) or a /dev/video path; exposure in the backend's units.
    params: {source: 0, frames: 8, exposure: null, white_balance_k: null}
  motion:
    plugin: marlin
    # PLACEHOLDER: the controller's serial port, and the rough surface height from step 1.
    params: {port: /dev/ttyACM0, surface_z_mm: 1.0, home_on_open: true, overtravel_mm: 0.02}
  meter:
    plugin: keithley2400
    # PLACEHOLDER: the source meter's VISA resource, e.g. GPIB0::24::INSTR or
    # TCPIP::192.0.2.10::5025::SOCKET (a LAN-to-serial/GPIB adapter).
    params: {resource: "GPIB0::24::INSTR", mode: buffered, source_delay_s: 0.25}
  light:
    plugin: led-board
    # PLACEHOLDER: the Arduino's serial port (firmware in firmware/leds/).
    params: {port: /dev/ttyACM1}
effector:
  plugin: fourpoint
  devices: {motion: motion, meter: meter, light: light}
  params: {v_start: -40, v_stop: 40, points: 40, touch: onset, height_map_points: 4}
layout:
  # PLACEHOLDER: where the drops were cast, in the robot frame, and what each one is.
  grid: {rows: 5, cols: 7, pitch_mm: 10, origin_mm: [30, 25]}
  metadata:
    composition: {linspace: [0, 1]}
pipeline:
  - {stage: capture, devices: {camera: camera}}
  # PLACEHOLDER: the calibration file made in step 2 (relative to this recipe's folder).
  - {stage: rectify, params: {calibration: bench.json}}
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
  - {plugin: film-maps, params: {value_field: g_ph_S, trend_key: composition}}
output:
  dir: runs
  synchronous: full  # a real bench: survive a power cut as well as a crash
