"""Control: plant models in the paper's notation (``model``, Eq. 1), the MPC and Kalman
predictor (``mpc``, Eqs. 2-8), controller design from a model (``design``, what
``elps-design`` runs), the firmware's C header of gains (``c_header``), and control across a
one-tick command delay (``delay``)."""
