"""Control across a one-tick command delay (the ``link`` backend and the firmware's mode ``i``).

On those links the device samples at tick k, the host answers, and the device applies the
answer at tick k+1: the command computed from y[k] acts over [k+1, k+2), while over [k, k+1)
the previous command u[k-1] is still applied. The Kalman predictor of Eq. 8 handles that
exactly: updated with the input in flight, x~[k+1|k] = G x~[k|k-1] + H u[k-1] + L (y[k] -
C x~[k|k-1]) is the predicted state at the tick where the new command takes effect, and
Eq. 7 from there, u[k] = K1 (Yd - Kca x~[k+1|k]), uses the references for steps
k+2..k+Hp+1 (``run_protocol(..., command_delay_ticks=1)`` shifts the window).

``CommandDelay`` gives any backend that delay, so that the simulated rig reproduces the
link's timing in-process (``acquire(..., command_delay_ticks=1)`` on the sim backend).
"""

from __future__ import annotations

import numpy as np

from elps.acquisition.backend import Backend, ForwardingBackend, RigReading
from elps.acquisition.control.mpc import MPCController


class DelayCompensatedMPC:
    """The paper's MPC and observer for inputs that take effect one tick late.

    Same interface as ``MPCController`` (``gains``, ``u_limit_V``, ``y_hat``, ``initialize``,
    ``step``); ``step(y, Yd)`` takes the references for steps k+2..k+Hp+1 (Hp, p) and returns
    the clamped command (V) that the rig applies from the next tick on.
    """

    def __init__(self, controller: MPCController) -> None:
        self.controller = controller
        self.gains = controller.gains
        self.u_limit_V = controller.u_limit_V
        self._K1 = controller.gains.K1
        self._Kca = controller.gains.Kca
        self._u_in_flight = np.zeros(self._K1.shape[0])

    @property
    def y_hat(self) -> np.ndarray:
        """C x~[k|k-1] (p,) in cmH2O, before this tick's update."""
        return self.controller.y_hat

    def initialize(self, y: np.ndarray) -> np.ndarray:
        """The observer's fixed point for constant ``y`` and no input in flight."""
        self._u_in_flight[:] = 0.0
        return self.controller.initialize(y)

    def step(self, y: np.ndarray, Yd: np.ndarray) -> np.ndarray:
        """Update x~ with y[k] and the input in flight, then Eq. 7 from x~[k+1|k]."""
        x = self.controller.observe(self._u_in_flight, y)
        Yd = np.asarray(Yd, dtype=float)
        u = self._K1 @ (Yd.ravel() - self._Kca @ x)
        u = np.clip(u, -self.u_limit_V, self.u_limit_V)
        self._u_in_flight = u
        return u


class CommandDelay(ForwardingBackend):
    """``inner`` with each command applied one tick after it was given (0 V and the valve
    released before the first one). Everything else is forwarded."""

    def __init__(self, inner: Backend) -> None:
        super().__init__(inner)
        self._pending: tuple[np.ndarray, bool] = (np.zeros(2), False)

    def open(self) -> RigReading:
        """The inner backend's first reading."""
        self._pending = (np.zeros(2), False)
        return self.inner.open()

    def step(self, drive_V: np.ndarray, valve_on: bool) -> RigReading:
        """Apply the previous command for one tick; keep this one for the next."""
        applied, self._pending = self._pending, (np.array(drive_V, float), bool(valve_on))
        return self.inner.step(*applied)

    def safe_state(self) -> None:
        """Drop the pending command (0 V, valve released) and make the inner rig safe."""
        self._pending = (np.zeros(2), False)
        self.inner.safe_state()
