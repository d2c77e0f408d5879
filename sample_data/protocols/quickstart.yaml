# A 40-second tour of the protocol format: one stage per kind of waveform.
# Run it with:  elps-acquire sample_data/protocols/quickstart.yaml
name: quickstart
description: A short demo with a little of each waveform kind (40 s).
seed: 1
# A quarter-size camera keeps the demo's video near 90 MB (640x480 is the default).
camera: {width_px: 320, height_px: 240, um_per_px: 4.0}
stages:
  - name: constant
    duration_s: 6
    dP: 0      # a bare number is a constant, in cmH2O
    Pavg: 3
  - name: step
    duration_s: 6
    dP: {type: step, before: 0, after: 1, at_s: 1}
    Pavg: 3
  - name: ramp
    duration_s: 8
    dP: {type: ramp, start: 1, end: 2, start_s: 1, end_s: 7}
    Pavg: 3
  - name: sines
    duration_s: 8
    dP: 2
    Pavg:
      type: sines
      offset: 3
      components:
        - {amplitude: 1, frequency_hz: 0.25}
  - name: harmonics
    duration_s: 6
    dP:
      type: harmonics
      offset: 1
      fundamental_hz: 0.5
      amplitudes: [0.8, 0.3, 0.15]
      phases_deg: [0, 0, 0]
    Pavg: 3
  - name: table
    duration_s: 6
    dP: {type: table, file: invivo_table.csv, value_column: dP_cmH2O}
    Pavg: 3
