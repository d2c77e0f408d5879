"""Acquisition: everything that happens while the vessel is on the rig.

At the top, left to right along a run:

- ``config``: the rig, vessel, camera, controller and safety sections of a protocol.
- ``waveforms``, ``protocol``: the protocol format, its checks and the sampled references.
- ``valve``: the four-way valve's toggle rule.
- ``sensors``: the pressure sensors' transfer function (counts <-> cmH2O).
- ``backend``: the interface the control loop drives (``Backend``, ``RigReading``,
  ``CameraFrame``).
- ``loop``: the control loop and interlocks.
- ``session``: one acquisition from a protocol file (what ``elps-acquire`` runs).

Subpackages:

- ``control``: plant models (Eq. 1), the paper's MPC and observer (Eqs. 2-8), controller
  design (``elps-design``), the firmware's C header, one-tick command delay.
- ``identification``: the subspace + prediction-error estimator, excitation signals, the
  workflow behind ``elps-identify``.
- ``sim``: the simulated rig, vessel and camera, the ``sim`` backend, calibration of the rig
  against an identified model.
- ``hardware``: the ``uno32`` and ``link`` serial backends, their device emulators, camera
  capture, real-time scheduling.
"""
