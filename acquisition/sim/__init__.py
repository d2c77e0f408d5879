"""The simulated rig: hydraulics of stages, syringes, valve and fluid path (``rig``), a
contracting vessel (``vessel``), a bright-field camera (``camera``), the ``sim`` backend that
ties them together (``backend``), and calibration of the rig against an identified model
(``calibration``)."""
