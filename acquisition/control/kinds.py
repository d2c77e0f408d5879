"""Which control law a run uses (``controller.kind``) and the per-tick controller of each.

- ``paper``: the paper's MPC and Kalman predictor (Eqs. 2-8, ``control.mpc``), no integral
  action; what the original firmware runs on the board.
- ``offset_free``: the same cost and weights on a disturbance-augmented model with a
  steady-state target each tick (``control.offset_free``): no steady error under a constant
  mismatch between the model and the rig.
- ``constrained``: the offset-free cost with the drive, rate, stage and (soft) pressure
  limits, a QP solved exactly each tick (``control.constrained``).
- ``auto`` (default): ``offset_free`` wherever the host runs the loop, ``paper`` on the board
  (uno32 in mode c).

Every kind is built from the paper design of the run (``control.design.Design``: from the
protocol's controller section or a gains.json), so that the model, horizon, weights and noise
covariances mean the same thing for every kind.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from typing import Any

from elps.acquisition.config import ControllerConfig, RigConfig
from elps.acquisition.control.constrained import ConstrainedMPC, Limits
from elps.acquisition.control.delay import DelayCompensatedMPC
from elps.acquisition.control.mpc import MPCController
from elps.acquisition.control.offset_free import OffsetFreeMPC, offset_free_from
from elps.errors import InputError

KINDS = ("paper", "offset_free", "constrained")


def resolve_kind(
    cfg: ControllerConfig, board_mpc: bool, loaded: Any = None, source: str = "controller.gains"
) -> str:
    """The kind a run uses: ``cfg.kind``, with 'auto' resolved; ``board_mpc`` is True when the
    law runs on the original firmware (uno32, mode c), which runs only the paper's law.

    ``loaded``: the design (``control.design.Design``) read from the protocol's
    ``controller.gains`` (``source``, for the messages), whose kind rules: 'auto' takes it and
    any other kind that differs from it is refused, since the file's gains, observer and
    disturbance model were designed for the file's kind.
    """
    kind = cfg.kind
    if loaded is not None:
        if kind not in ("auto", loaded.kind):
            raise InputError(
                f"controller.kind: {kind!r}, but {source} holds a design of kind "
                f"{loaded.kind!r} (the file's kind rules); set controller.kind: {loaded.kind} "
                f"(or auto), or redesign with elps-design --kind {kind}"
            )
        kind = loaded.kind
        if board_mpc and kind != "paper":
            raise InputError(
                f"{source} holds a design of kind {kind!r}, but the uno32 backend in "
                "mode c runs the paper's law compiled into the board's firmware; use a paper "
                "design there (elps-design --kind paper), or run the host-side modes "
                "(--uno32-mode i|d) or the link backend"
            )
        return kind
    if kind == "auto":
        return "paper" if board_mpc else "offset_free"
    if board_mpc and kind != "paper":
        raise InputError(
            f"controller.kind: {kind!r}: the uno32 backend in mode c runs the paper's law "
            "compiled into the board's firmware; use controller.kind: paper (or auto) there, "
            "or run the host-side modes (--uno32-mode i|d) or the link backend"
        )
    return kind


def run_settings(
    cfg: ControllerConfig, loaded: Any = None, source: str = "controller.gains"
) -> ControllerConfig:
    """The controller section a run's controller is built from: ``cfg``, with the disturbance
    model of the design ``loaded`` from ``controller.gains`` (``source``) when that design is
    not the paper law. A disturbance setting the protocol gives explicitly and that differs
    from the file's is refused (the file's observer was designed for its own)."""
    if loaded is None or loaded.kind == "paper":
        return cfg
    for key, value in (
        ("disturbance", loaded.disturbance),
        ("disturbance_Qn", loaded.disturbance_Qn),
    ):
        given = getattr(cfg, key)
        same = given == value if isinstance(value, str) else math.isclose(given, value)
        if key in cfg.model_fields_set and not same:
            raise InputError(
                f"controller.{key}: {given!r}, but {source} was designed with {key} = "
                f"{value!r}; leave controller.{key} out (the file's rules) or redesign with it"
            )
    return cfg.model_copy(
        update={"disturbance": loaded.disturbance, "disturbance_Qn": loaded.disturbance_Qn}
    )


def limits(cfg: ControllerConfig, rig: RigConfig, loop_rate_hz: float, hardware: bool) -> Limits:
    """The constrained MPC's limits from the protocol's controller and rig sections;
    ``hardware``: the loop runs against a real clock (the time budget applies)."""
    budget = cfg.qp_time_budget_s
    if budget == "auto":
        budget = 0.5 / loop_rate_hz if hardware else None
    return Limits(
        u_limit_V=cfg.u_limit_V,
        du_limit_V=cfg.du_limit_V,
        stage_limit_mm=cfg.stage_limit_mm,
        servo_gain_mm_s_per_V=tuple(rig.servo_gain_mm_s_per_V),
        pressure_limit_cmH2O=cfg.pressure_soft_limit_cmH2O,
        time_budget_s=budget,
    )


def build_controller(
    kind: str,
    design: Any,
    cfg: ControllerConfig,
    command_delay_ticks: int = 0,
    rig: RigConfig | None = None,
    hardware: bool = False,
) -> MPCController | DelayCompensatedMPC | OffsetFreeMPC | ConstrainedMPC:
    """The per-tick controller of ``kind`` for the paper ``design`` (``Design``) and the
    protocol's controller section, for inputs that take effect ``command_delay_ticks`` (0 or 1)
    ticks late. ``rig`` (servo gains) and ``hardware`` (a real clock) matter to 'constrained'."""
    if kind == "paper":
        controller = MPCController(design.gains, design.L, cfg.u_limit_V)
        return DelayCompensatedMPC(controller) if command_delay_ticks else controller
    settings = {
        "disturbance": cfg.disturbance,
        "Qd": cfg.disturbance_Qn,
        "filter_samples": cfg.moving_average_samples,
    }
    if kind == "offset_free":
        return OffsetFreeMPC(offset_free_from(design, settings), cfg.u_limit_V, command_delay_ticks)
    if kind == "constrained":
        bounds = limits(cfg, rig or RigConfig(), 1.0 / design.model.Ts, hardware)
        return ConstrainedMPC(offset_free_from(design, settings), bounds, command_delay_ticks)
    raise InputError(f"controller.kind: expected one of {', '.join(KINDS)}, got {kind!r}")


def controller_metadata(kind: str, controller: Any) -> dict[str, Any]:
    """What the run's metadata records of the controller beyond the paper gains, with its
    valve-switch compensation (``control.valve_switch``) under ``valve_switch``."""
    switch = getattr(controller, "switch_metadata", None)
    valve_switch = switch() if switch is not None else {"compensation": "none"}
    if kind == "offset_free":
        meta = controller.design.to_dict()
    elif kind == "constrained":
        meta = {**controller.design.to_dict(), "kind": kind, "limits": asdict(controller.limits)}
    else:
        meta = {"kind": kind}
    return {**meta, "valve_switch": valve_switch}


__all__ = [
    "KINDS",
    "build_controller",
    "controller_metadata",
    "limits",
    "resolve_kind",
    "run_settings",
]
