# Paper Fig. 5: an in-vivo-like pressure gradient, reproduced from the first three harmonics
# of an oscillating waveform, at a constant transmural pressure of 3 cmH2O. The gradient dips
# below zero for about a fifth of each cycle (flow reversal) and peaks near 2.2 cmH2O.
name: fig5_invivo
description: >-
  First three harmonics of an oscillating in-vivo dP waveform with flow reversal, fundamental
  0.15 Hz, at Pavg 3 cmH2O (Kornuta et al., Fig. 5).
stages:
  - name: equilibrate
    duration_s: 40
    dP: 0
    Pavg: 3
  - name: invivo
    duration_s: 140  # 21 cycles
    dP:
      type: harmonics
      offset: 0.5
      fundamental_hz: 0.15
      amplitudes: [1.0, 0.45, 0.2]
      phases_deg: [0, -90, 180]
    Pavg: 3
