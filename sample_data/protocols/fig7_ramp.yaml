# Paper Fig. 7: ramping the pressure gradient from 0 to 3 cmH2O over 3 min at Pavg 3 cmH2O
# inhibits pumping; the flow rises linearly while the mean wall shear stress levels off.
name: fig7_ramp
description: >-
  Equilibrate 60 s at dP 0, then ramp dP 0 -> 3 cmH2O over 3 min at Pavg 3 cmH2O
  (Kornuta et al., Fig. 7).
stages:
  - name: equilibrate
    duration_s: 60
    dP: 0
    Pavg: 3
  - name: ramp
    duration_s: 180
    dP: {type: ramp, start: 0, end: 3}  # end_s defaults to the end of the stage
    Pavg: 3
