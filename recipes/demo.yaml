# A toy lab: no hardware, no simulator. It shows the engine and the store at work:
# 40 films x 6 fixed contacts = 240 measurements in 512 simulated seconds (8.5 minutes), which
# at time_scale 25 is about 22 s of wall time (--time-scale inf: a few seconds).
name: demo
description: Toy instrument at fixed poses on a 5 x 8 grid
seed: 1
clock:
  simulated: true
  time_scale: 25
devices:
  meter:
    plugin: demo-meter
    params: {latency_s: 0.2, noise: 0.01}
  stage:
    plugin: demo-stage
effector:
  plugin: demo-probe
  devices: {meter: meter, stage: stage}
  params: {samples: 5}
layout:
  grid: {rows: 5, cols: 8, pitch_mm: 10, origin_mm: [10, 10]}
  metadata:
    composition: {linspace: [0, 1]}
pipeline:
  - stage: demo-targets
    params: {k: 6, radius_mm: 3}
  - stage: measure
output:
  dir: runs
