# Paper Fig. 4: the controller sets dP and Pavg independently. Three one-minute stages:
# (a) dP varies while Pavg stays at 3 cmH2O, (b) both vary, (c) Pavg varies while dP stays
# constant. Every frequency makes a whole number of cycles in 60 s, so each stage ends where
# the next begins (dP 1.5, Pavg 3).
name: fig4_triad
description: >-
  Independent control of dP and Pavg (Kornuta et al., Fig. 4): varying dP at constant Pavg,
  both varying, varying Pavg at constant dP.
stages:
  - name: a_varying_dP
    duration_s: 60
    dP:
      type: sines
      offset: 1.5
      components:
        - {amplitude: 1.0, frequency_hz: 0.1}
        - {amplitude: 0.5, frequency_hz: 0.25}
    Pavg: 3
  - name: b_both_varying
    duration_s: 60
    dP:
      type: sines
      offset: 1.5
      components:
        - {amplitude: 1.0, frequency_hz: 0.15}
        - {amplitude: 0.5, frequency_hz: 0.4}
    Pavg:
      type: sines
      offset: 3
      components:
        - {amplitude: 1.0, frequency_hz: 0.1}
        - {amplitude: 0.5, frequency_hz: 0.25, phase_deg: 180}
  - name: c_varying_Pavg
    duration_s: 60
    dP: 1.5
    Pavg:
      type: sines
      offset: 3
      components:
        - {amplitude: 1.0, frequency_hz: 0.2}
        - {amplitude: 0.5, frequency_hz: 0.5}
