# Paper section 2.1: does a steady pressure gradient change the phasic contractions?
# Equilibrate at a transmural pressure of 3 cmH2O, record 5 min without flow (dP = 0), then
# 5 min with dP = 1 cmH2O at the same Pavg. The paper found a lower contraction frequency
# under flow (p < 0.05, n = 5, paired two-tailed t-test).
name: validation
description: >-
  Equilibration at Pavg 3 cmH2O (2 min), then 5 min at dP 0 and 5 min at dP 1 cmH2O
  (Kornuta et al., section 2.1).
seed: 0
stages:
  - name: equilibrate
    duration_s: 120
    dP: 0
    Pavg: 3
    note: vessel settles at the working transmural pressure; not analysed
  - name: no_flow
    duration_s: 300
    dP: 0
    Pavg: 3
    note: control period, no imposed flow
  - name: flow
    duration_s: 300
    dP: 1
    Pavg: 3
    note: steady pressure gradient of 1 cmH2O, same transmural pressure
