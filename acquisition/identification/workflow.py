"""The identification workflow of the paper (its Fig. 2, Fig. 9 and Appendix A): what
``elps-identify`` does.

1. ``excitation_run``: an open-loop run with a band-limited random binary input on both drives
   (the paper: ±0.6 V, 30 Hz band, 300 Hz sampling), logged as a run directory. The input is
   applied to the drives directly; the valve stays put.
2. ``read_record``: inputs u = [u1, u2] (V) and outputs y = [dP, Pavg] (cmH2O, from the raw
   sensor pressures p1, p2) from a run directory or a CSV file.
3. ``identify_record``: ``estimator.identify`` on the first part of the record,
   validated on the rest (free simulation and one-step prediction fits, Fig. 2a), the singular
   values σmax/σmin of the model's frequency response (Fig. 2b), and the SISO model from the
   mean syringe velocity (Eq. A.1) to dP with its Bode plot, step response, 2 % settling
   time and the flow window it recommends (> 10 settling times; Appendix A, Fig. 9).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import control
import numpy as np
import pandas as pd
import yaml
from pydantic import ValidationError

import elps
from elps.acquisition.backend import Backend
from elps.acquisition.control.model import StateSpaceModel, save_model
from elps.acquisition.identification.estimator import Status, compare, identify, silent
from elps.acquisition.identification.excitation import multisine, prbs, random_binary
from elps.acquisition.loop import CONTROL_COLUMNS, run_protocol
from elps.acquisition.protocol import (
    Protocol,
    Stage,
    load_protocol,
    protocol_path,
    reference_arrays,
    resolved_config,
)
from elps.acquisition.sim.backend import SimBackend
from elps.errors import InputError
from elps.rundir import RunWriter, read_metadata, read_table

log = logging.getLogger(__name__)

SIGNALS = ("rbs", "prbs", "multisine")
SETTLING_THRESHOLD = 0.02
"""Settling band of Appendix A: 2 % of the final value."""
WINDOW_SETTLING_TIMES = 10
"""A flow window (Eq. 9) should span more than this many settling times (Appendix A)."""
NYQUIST_FRACTION = 0.99
"""Frequency plots end just below the Nyquist frequency."""


@dataclass(frozen=True)
class _Horizon:
    Hp: int = 1


class _OpenLoopInput:
    """Plays the controller's part in ``run_protocol``: applies a precomputed input (N, 2) in V,
    one row per tick, whatever the outputs. No observer: the logged estimates are NaN."""

    gains = _Horizon()

    def __init__(self, u_V: np.ndarray, u_limit_V: float) -> None:
        self._u = np.clip(u_V, -u_limit_V, u_limit_V)
        self._k = 0
        self.u_limit_V = u_limit_V
        self.y_hat = np.full(2, np.nan)

    def initialize(self, y: np.ndarray) -> None:
        self._k = 0

    def step(self, y: np.ndarray, Yd: np.ndarray) -> np.ndarray:
        u = self._u[min(self._k, len(self._u) - 1)]
        self._k += 1
        return u


def _load(protocol: str | Path | None) -> Protocol:
    if protocol is None:
        stage = Stage(name="excitation", duration_s=1, dP=0, Pavg=0)
        return Protocol(name="identification", stages=(stage,))
    return load_protocol(protocol_path(protocol))


def excitation_protocol(
    protocol: str | Path | None = None,
    *,
    duration_s: float = 60.0,
    rate_hz: float = 300.0,
    seed: int | None = None,
) -> Protocol:
    """The protocol an excitation run records: the rig, vessel and safety sections (and seed)
    of ``protocol`` (default: the default simulated rig), one stage of ``duration_s`` s at
    ``rate_hz``, no camera. Refused with InputError when it cannot run, so that a caller can
    check before writing anything."""
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise InputError(f"duration_s: expected a positive record length in s, got {duration_s}")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise InputError(f"rate_hz: expected a positive sampling rate in Hz, got {rate_hz}")
    if seed is not None and (
        isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0
    ):
        raise InputError(f"seed: expected an integer >= 0, got {seed!r}")
    base = _load(protocol)
    config = resolved_config(base)
    config.update(
        name="identification",
        loop_rate_hz=float(rate_hz),
        seed=base.seed if seed is None else int(seed),
        stages=[{"name": "excitation", "duration_s": float(duration_s), "dP": 0, "Pavg": 0}],
    )
    config["camera"]["enabled"] = False
    try:
        return Protocol.model_validate(config)
    except ValidationError as exc:
        problem = exc.errors()[0]
        where = ".".join(str(part) for part in problem["loc"]) or "protocol"
        raise InputError(f"excitation run: {where}: {problem['msg']}") from None


def excitation_run(
    out: str | Path,
    protocol: str | Path | None = None,
    *,
    duration_s: float = 60.0,
    amplitude_V: float = 0.6,
    band_hz: float = 30.0,
    rate_hz: float = 300.0,
    signal: str = "rbs",
    seed: int | None = None,
    progress: bool = False,
    backend: Backend | None = None,
    command_delay_ticks: int | None = None,
) -> Path:
    """Run an open-loop excitation and write its run directory.

    Parameters
    ----------
    out : the run directory to create.
    protocol : a protocol YAML (or shipped name) whose rig, vessel and safety sections and
        seed describe the rig; default: the default simulated rig. Its stages are not used.
    duration_s : record length in s.
    amplitude_V, band_hz : the input's level (±V) and band edge (Hz), independent per drive.
    rate_hz : sampling (loop) rate in Hz.
    signal : 'rbs' (random binary, the paper's), 'prbs' or 'multisine'
        (``elps.acquisition.identification.excitation``).
    seed : vessel, noise and RBS seed (default: the protocol's).
    backend : the rig, opened by the run; default the simulated rig of ``protocol``. On
        hardware: the original firmware's mode ``i`` (``Uno32Backend``).
    command_delay_ticks : ticks before the backend applies a command (default: the
        backend's ``command_delay_ticks``; 1 for ``Uno32Backend``); recorded in the metadata
        so that ``read_record`` lines each input up with the tick it acted on.

    Returns
    -------
    The run directory; its control stream holds u1, u2 (the commanded V), p1, p2, x1, x2.
    The metadata records ``kind: identification``, the excitation and the command delay.
    """
    if signal not in SIGNALS:
        raise InputError(f"signal: expected one of {', '.join(SIGNALS)}, got {signal!r}")
    protocol_obj = excitation_protocol(protocol, duration_s=duration_s, rate_hz=rate_hz, seed=seed)
    seed = protocol_obj.seed
    refs = reference_arrays(protocol_obj)
    n = len(refs.t_s)
    Ts = 1.0 / rate_hz
    if signal == "rbs":
        u = random_binary(n, amplitude_V, band_hz, Ts, rng=seed, n_inputs=2)
    elif signal == "prbs":
        u = prbs(n, amplitude_V, band_hz, Ts, n_inputs=2)
    else:
        u = multisine(n, amplitude_V, band_hz, Ts, n_inputs=2)
    rig = backend or SimBackend(
        protocol_obj.rig, protocol_obj.vessel, protocol_obj.camera, rate_hz, protocol_obj.seed
    )
    delay = rig.command_delay_ticks if command_delay_ticks is None else int(command_delay_ticks)
    if delay < 0:
        raise InputError(f"command_delay_ticks: expected an integer >= 0, got {delay}")
    excitation = {
        "signal": signal,
        "amplitude_V": amplitude_V,
        "band_hz": band_hz,
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "seed": seed,
    }
    metadata = {
        "kind": "identification",
        "package_version": elps.__version__,
        "protocol": resolved_config(protocol_obj),
        "backend": rig.name,
        "command_delay_ticks": delay,
        "seed": seed,
        "loop_rate_hz": rate_hz,
        "n_ticks": n,
        "duration_s": duration_s,
        "stages": [{"index": 0, "name": "excitation", "start_s": 0.0, "duration_s": duration_s}],
        "excitation": excitation,
        "model": None,
        "gains": None,
        "vessel_properties": rig.vessel.props.__dict__ if isinstance(rig, SimBackend) else None,
        "camera": None,
    }
    writer = RunWriter(
        out,
        metadata,
        yaml.safe_dump(resolved_config(protocol_obj), sort_keys=False),
        CONTROL_COLUMNS,
        rig.truth_columns,
        truth_transform=rig.truth_from_raw,
    )
    log.info("identification run %s: %s ±%g V, %g Hz band", out, signal, amplitude_V, band_hz)
    outcome = run_protocol(
        refs,
        rig,
        _OpenLoopInput(u, protocol_obj.controller.u_limit_V),
        writer,
        safety=protocol_obj.safety,
        moving_average_samples=1,
        valve_toggle_mm=math.inf,
        progress=progress,
        command_delay_ticks=delay,
    )
    outcome.require_completed(f"{out}: the identification run", "lower amplitude_V or duration_s")
    return Path(out)


@dataclass(frozen=True, eq=False)
class Record:
    """An input/output record for identification.

    u : (N, 2) drive voltages [u1, u2] in V; y : (N, 2) [dP, Pavg] in cmH2O; Ts : s.
    x : (N, 2) stage positions [x1, x2] in mm, or None; valve : (N,) 1 while toggled, or None.
    source : where it was read from.
    """

    u: np.ndarray
    y: np.ndarray
    Ts: float
    x: np.ndarray | None = None
    valve: np.ndarray | None = None
    source: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    def split(self, fraction: float) -> tuple[slice, slice]:
        """(estimation, validation) slices: the first ``fraction`` of the record, the rest."""
        if not 0 < fraction < 1:
            raise InputError(f"estimation fraction: expected a number in (0, 1), got {fraction}")
        k = int(round(len(self.u) * fraction))
        return slice(0, k), slice(k, len(self.u))


def _column(frame: pd.DataFrame, names: tuple[str, ...], source: str) -> np.ndarray | None:
    present = [n for n in names if n in frame.columns]
    if not present:
        return None
    if len(present) < len(names):
        raise InputError(f"{source}: has {present} but not all of {list(names)}")
    return frame[list(names)].to_numpy(dtype=float)


def read_record(path: str | Path) -> Record:
    """Read u, y (and stage positions, valve) from a run directory or a CSV file.

    A run directory: its control stream's u1, u2 (V) and raw p1, p2 (cmH2O), with
    dP = p1 - p2, Pavg = (p1 + p2)/2, x1, x2 and valve; Ts from ``loop_rate_hz``. With a
    ``command_delay_ticks`` d in its metadata, u[k] is the command logged at tick k - d (0 V
    before the first), the input that acted during tick k. A CSV: columns
    ``t_s`` (uniformly sampled, s), ``u1``, ``u2`` (V) and either ``dP``, ``Pavg`` or ``p1``,
    ``p2`` (cmH2O), optionally ``x1``, ``x2`` (mm) and ``valve``.
    """
    path = Path(path)
    source = str(path)
    if path.is_dir():
        meta = read_metadata(path)
        frame, _ = read_table(path / "control")
        Ts = 1.0 / float(meta["loop_rate_hz"])
    else:
        try:
            frame = pd.read_csv(path, comment="#")
        except FileNotFoundError:
            raise InputError(f"{source}: not found; expected a run directory or a CSV") from None
        except (OSError, ValueError, pd.errors.ParserError) as exc:
            raise InputError(f"{source}: cannot read the CSV ({exc})") from None
        meta = {}
        if "t_s" not in frame.columns:
            raise InputError(f"{source}: expected a t_s column (sample times in s)")
        dt = np.diff(frame["t_s"].to_numpy(dtype=float))
        if dt.size == 0 or not np.all(dt > 0) or np.ptp(dt) > 1e-6 * dt.mean() + 1e-9:
            raise InputError(f"{source}: t_s must increase in uniform steps (one sample time)")
        Ts = float(dt.mean())
    u = _column(frame, ("u1", "u2"), source)
    # a run's dP, Pavg columns are moving averages: use its raw sensor pressures
    y = None if path.is_dir() else _column(frame, ("dP", "Pavg"), source)
    p = _column(frame, ("p1", "p2"), source)
    if y is None and p is not None:
        y = np.column_stack([p[:, 0] - p[:, 1], 0.5 * (p[:, 0] + p[:, 1])])
    if u is None or y is None:
        raise InputError(f"{source}: expected columns u1, u2 and p1, p2 (or dP, Pavg)")
    delay = int(meta.get("command_delay_ticks") or 0)
    if delay:
        u = np.vstack([np.zeros((delay, u.shape[1])), u[:-delay]])
    x = _column(frame, ("x1", "x2"), source)
    valve = frame["valve"].to_numpy(dtype=float) if "valve" in frame.columns else None
    for name, a in (("u", u), ("y", y), ("x", x)):
        if a is not None and not np.all(np.isfinite(a)):
            raise InputError(f"{source}: {name} holds NaN or inf")
    return Record(u=u, y=y, Ts=Ts, x=x, valve=valve, source=source, meta=meta)


def mean_syringe_velocity(x_mm: np.ndarray, valve: np.ndarray | None, Ts: float) -> np.ndarray:
    """v(k) = (Δx1,k δk - Δx2,k δk) / (2 Ts) of Eq. A.1, in mm/s, (N,).

    Δx_i,k = x_i[k+1] - x_i[k] is the motion during tick k (the last sample repeats the one
    before), δk = +1 with the valve off and -1 with it on.
    """
    dx = np.diff(x_mm, axis=0)
    dx = np.vstack([dx, dx[-1:]])
    delta = 1.0 if valve is None else np.where(np.asarray(valve) > 0.5, -1.0, 1.0)
    return (dx[:, 0] * delta - dx[:, 1] * delta) / (2.0 * Ts)


@dataclass(frozen=True, eq=False)
class SisoResult:
    """The SISO model of Appendix A: mean syringe velocity (mm/s) to dP (cmH2O).

    model : identified SISO model; fit_percent : free-simulation validation fit;
    settling_time_s : 2 % settling time of its step response; window_s : the shortest flow
    window of Eq. 9, WINDOW_SETTLING_TIMES settling times; t_s, step : the step response.
    """

    model: StateSpaceModel
    fit_percent: float
    settling_time_s: float
    window_s: float
    t_s: np.ndarray
    step: np.ndarray


def settling_time_s(model: StateSpaceModel, duration_s: float | None = None) -> float:
    """2 % settling time (s) of the step response of a SISO model (``control.step_info``)."""
    sys = control.ss(model.G, model.H, model.C, model.D, model.Ts)
    if duration_s is None:
        slowest = np.max(np.abs(model.poles()))
        tau = -model.Ts / math.log(slowest) if 0 < slowest < 1 else 100 * model.Ts
        duration_s = max(20 * tau, 100 * model.Ts)
    t = np.arange(0, duration_s + model.Ts / 2, model.Ts)
    info = control.step_info(sys, t, SettlingTimeThreshold=SETTLING_THRESHOLD)
    return float(info["SettlingTime"])


def siso_velocity_model(
    record: Record,
    order: int = 3,
    fraction: float = 0.5,
    duration_s: float = 5.0,
    status: Status | None = None,
) -> SisoResult:
    """Identify the SISO model of Appendix A from mean syringe velocity (Eq. A.1) to dP.

    ``status`` hears the estimator's progress (``estimator.identify``)."""
    if record.x is None:
        raise InputError(f"{record.source}: no stage positions x1, x2: cannot form Eq. A.1")
    v = mean_syringe_velocity(record.x, record.valve, record.Ts)[:, None]
    dP = record.y[:, :1]
    est, val = record.split(fraction)
    model = identify(v[est], dP[est], record.Ts, order, status=status)
    fit = float(compare(model, v[val], dP[val]).fit_simulation_percent[0])
    t_settle = settling_time_s(model)
    t, step = model.step(np.ones(1), max(duration_s, 3 * t_settle))
    return SisoResult(
        model=model,
        fit_percent=fit,
        settling_time_s=t_settle,
        window_s=WINDOW_SETTLING_TIMES * t_settle,
        t_s=t,
        step=step[:, 0],
    )


def frequency_singular_values(
    model: StateSpaceModel, freq_hz: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """σmax and σmin (each (F,)) of the frequency response C (e^{jωTs} I - G)^-1 H + D."""
    sys = control.ss(model.G, model.H, model.C, model.D, model.Ts)
    resp = sys.frequency_response(2 * np.pi * np.asarray(freq_hz, dtype=float))
    fresp = np.moveaxis(np.asarray(resp.frdata), -1, 0)  # (F, p, m)
    s = np.linalg.svd(fresp, compute_uv=False)
    return s[:, 0], s[:, -1]


@dataclass(frozen=True, eq=False)
class IdentificationResult:
    """What ``identify_record`` found and wrote.

    model : the MIMO model (u1, u2 → dP, Pavg) at the record's rate.
    fit_simulation_percent, fit_prediction_percent : (2,) validation fits (free simulation,
        one-step prediction), %.
    siso : the Appendix A model, or None without stage positions.
    files : {name: path} of what was written.
    """

    model: StateSpaceModel
    fit_simulation_percent: np.ndarray
    fit_prediction_percent: np.ndarray
    siso: SisoResult | None
    files: dict[str, Path]


def identify_record(
    record: Record,
    order: int = 6,
    out: str | Path | None = None,
    fraction: float = 0.5,
    siso_order: int = 3,
    status: Status | None = None,
    **identify_options: Any,
) -> IdentificationResult:
    """Identify the rig from a record and (with ``out``) write the model and its figures.

    The first ``fraction`` of the record estimates, the rest validates. Written into ``out``:
    ``model.json`` (reference layout, loadable by ``load_model``), ``validation.png``
    (Fig. 2a), ``singular_values.png`` (Fig. 2b), ``siso.png`` (Fig. 9: Bode plot and step
    response with the 2 % settling time). ``status`` is told each step as it starts, and the
    estimator's progress within (``estimator.identify``).
    """
    say = status or silent
    est, val = record.split(fraction)
    say(
        f"identifying the order-{order} model (u1, u2 -> dP, Pavg) on the first "
        f"{est.stop - est.start} samples"
    )
    model = identify(
        record.u[est], record.y[est], record.Ts, order, status=status, **identify_options
    )
    say(f"validating on the other {val.stop - val.start} samples")
    fits = compare(model, record.u[val], record.y[val])
    siso = None
    if record.x is not None:
        say(f"identifying the order-{siso_order} SISO model (syringe velocity -> dP, App. A)")
        siso = siso_velocity_model(record, siso_order, fraction, status=status)
    info = dict(model.meta)
    info["identification"] = {
        **info.get("identification", {}),
        "validation_fit_simulation_percent": fits.fit_simulation_percent.tolist(),
        "validation_fit_prediction_percent": fits.fit_prediction_percent.tolist(),
        "estimation_samples": est.stop - est.start,
        "validation_samples": val.stop - val.start,
    }
    meta = {
        "description": (
            f"Identified discrete-time state-space model (elps-identify, elps "
            f"{elps.__version__}), x[k+1] = G x[k] + H u[k] + K e[k], y[k] = C x[k] + D u[k] "
            "+ e[k]. Inputs u = servo-drive voltages [u1, u2] in V; outputs y = [dP, Pavg] in "
            "cmH2O."
        ),
        "source": record.source,
        "excitation": record.meta.get("excitation"),
        **info,
    }
    if siso is not None:
        meta["siso_velocity_to_dP"] = {
            "order": siso.model.n,
            "validation_fit_percent": siso.fit_percent,
            "settling_time_2pct_s": siso.settling_time_s,
            "recommended_window_s": siso.window_s,
        }
    model = StateSpaceModel(
        G=model.G, H=model.H, C=model.C, D=model.D, Ts=model.Ts, K=model.K, meta=meta
    )
    files: dict[str, Path] = {}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        say("writing model.json and the figures")
        files["model"] = save_model(model, out / "model.json")
        files["validation"] = _validation_figure(record, val, fits, out / "validation.png")
        files["singular_values"] = _sigma_figure(model, out / "singular_values.png")
        if siso is not None:
            files["siso"] = _siso_figure(siso, out / "siso.png")
    return IdentificationResult(
        model=model,
        fit_simulation_percent=fits.fit_simulation_percent,
        fit_prediction_percent=fits.fit_prediction_percent,
        siso=siso,
        files=files,
    )


def _figure(rows: int, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, 1)


def _validation_figure(record: Record, val: slice, fits, path: Path) -> Path:
    fig, axes = _figure(2, 6)
    t = np.arange(val.start, val.stop) * record.Ts
    for j, (ax, name) in enumerate(zip(axes, ("dP", "Pavg"), strict=True)):
        ax.plot(t, record.y[val, j], color="0.5", lw=0.8, label="measured")
        ax.plot(
            t,
            fits.y_simulated[:, j],
            color="C0",
            lw=0.8,
            label=f"simulated, fit {fits.fit_simulation_percent[j]:.1f} %",
        )
        ax.set_ylabel(f"{name} (cmH2O)")
        ax.legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("validation data: measured and simulated outputs (cf. Fig. 2a)")
    fig.savefig(path, dpi=110)
    return path


def _sigma_figure(model: StateSpaceModel, path: Path) -> Path:
    fig, ax = _figure(1, 4)
    freq = np.logspace(-2, np.log10(NYQUIST_FRACTION * 0.5 / model.Ts), 400)
    smax, smin = frequency_singular_values(model, freq)
    ax.semilogx(freq, 20 * np.log10(smax), label="σmax")
    ax.semilogx(freq, 20 * np.log10(smin), label="σmin")
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("singular value (dB, cmH2O/V)")
    ax.set_title(f"singular values of the n = {model.n} model (cf. Fig. 2b)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.savefig(path, dpi=110)
    return path


def _siso_figure(siso: SisoResult, path: Path) -> Path:
    fig, axes = _figure(3, 8)
    m = siso.model
    freq = np.logspace(-2, np.log10(NYQUIST_FRACTION * 0.5 / m.Ts), 400)
    sys = control.ss(m.G, m.H, m.C, m.D, m.Ts)
    resp = sys.frequency_response(2 * np.pi * freq)
    h = np.asarray(resp.frdata)[0, 0]
    mag, phase = np.abs(h), np.degrees(np.unwrap(np.angle(h)))
    axes[0].semilogx(freq, 20 * np.log10(mag))
    axes[0].set_ylabel("|dP / v| (dB, cmH2O per mm/s)")
    axes[1].semilogx(freq, phase)
    axes[1].set_ylabel("phase (deg)")
    axes[1].set_xlabel("frequency (Hz)")
    axes[2].plot(siso.t_s, siso.step)
    final = siso.step[-1]
    axes[2].axhspan(final * 0.98, final * 1.02, color="C1", alpha=0.2, label="±2 %")
    axes[2].axvline(
        siso.settling_time_s, color="C1", label=f"settling {siso.settling_time_s:.3f} s"
    )
    axes[2].set_xlabel("time (s)")
    axes[2].set_ylabel("dP step (cmH2O per mm/s)")
    axes[2].legend(loc="lower right", fontsize=8)
    fig.suptitle(
        f"SISO model, mean syringe velocity to dP (Eq. A.1, cf. Fig. 9): validation fit "
        f"{siso.fit_percent:.1f} %, window > {siso.window_s:.2f} s"
    )
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
    fig.savefig(path, dpi=110)
    return path


__all__ = [
    "IdentificationResult",
    "Record",
    "SisoResult",
    "excitation_run",
    "frequency_singular_values",
    "identify_record",
    "mean_syringe_velocity",
    "read_record",
    "settling_time_s",
    "siso_velocity_model",
]
