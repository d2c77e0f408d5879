"""Acquisition: everything that happens while the vessel is on the rig.

Modules, left to right along a run:

- ``config``: the rig, vessel, camera, controller and safety sections of a protocol.
- ``waveforms``, ``protocol``: the protocol format, its checks and the sampled references.
- ``model``: discrete state-space plant models (Eq. 1), JSON I/O, exact ZOH resampling.
- ``calibration``: fitting the simulated rig to an identified model.
- ``control``: the paper's MPC (Eqs. 2-7), Kalman predictor (Eq. 8), moving average.
- ``valve``: the four-way valve's toggle rule.
- ``rig``, ``vessel``, ``camera``, ``sim``: the simulated rig, vessel, camera and backend.
- ``backend``: the interface the control loop drives.
- ``loop``: the control loop and interlocks.
- ``session``: one acquisition from a protocol file (what ``elps-acquire`` runs).
"""
