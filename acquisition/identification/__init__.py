"""System identification: the estimator (``estimator.identify``: subspace, then
prediction-error refinement, like MATLAB's ssest), excitation signals (``excitation``), and
the paper's identification workflow behind ``elps-identify`` (``workflow``)."""
