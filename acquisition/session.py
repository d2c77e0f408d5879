"""One acquisition from a protocol file: resolve the model, design the controller, open the
backend and the run directory, run the loop. This is what ``elps-acquire`` does."""

from __future__ import annotations

import logging
import math
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np
import serial

import elps
from elps.acquisition.backend import Backend
from elps.acquisition.control.delay import CommandDelay
from elps.acquisition.control.design import Design, design, load_gains
from elps.acquisition.control.kinds import (
    build_controller,
    controller_metadata,
    resolve_kind,
    run_settings,
)
from elps.acquisition.control.model import (
    StateSpaceModel,
    load_model,
    model_to_dict,
    reference_model_path,
)
from elps.acquisition.control.mpc import MPCGains
from elps.acquisition.control.valve_switch import compensate_switches
from elps.acquisition.hardware.capture import (
    FRAME_COLUMNS,
    CaptureThread,
    FrameRecorder,
    FrameSource,
    open_frame_source,
)
from elps.acquisition.hardware.link import LinkBackend
from elps.acquisition.hardware.uno32 import Uno32Backend, Uno32Port, run_board_mpc
from elps.acquisition.loop import CONTROL_COLUMNS, INTERRUPTED, RunOutcome, run_protocol
from elps.acquisition.protocol import (
    Protocol,
    References,
    load_protocol,
    reference_arrays,
    resolved_config,
)
from elps.acquisition.protocol import protocol_path as resolve_protocol_path
from elps.acquisition.sim.backend import FRAME_READOUT_S, SimBackend
from elps.acquisition.sim.rig import leak_travel_mm, linear_model
from elps.acquisition.sim.vessel import draw_vessel, poiseuille_resistance
from elps.acquisition.waveforms import Table
from elps.acquisition.zeroing import (
    check_zeroing_backend,
    with_zeroing,
    zeroing_metadata,
    zeroing_ticks,
)
from elps.errors import InputError
from elps.live import LivePublisher
from elps.rundir import RunWriter
from elps.video import VideoWriter

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Acquisition:
    """The result of ``acquire``: where the run went and how it ended."""

    run_dir: Path
    outcome: RunOutcome


def resolve_model(protocol: Protocol, backend: str) -> StateSpaceModel:
    """The controller's plant model, resampled (exact ZOH) to the protocol's loop rate.

    ``controller.model`` is 'reference', 'rig', a JSON path (relative to the protocol file)
    or 'auto': 'reference' on every backend (``backend`` no longer changes it), so that a
    simulated run meets the same model error as a rig does. The authors' identified model
    carries a slow leak mode that the simulated rig does not have (DESIGN.md treats it as an
    identification artefact): the offset-free law (``controller.kind``) removes the constant
    error it causes; the paper's law, without integral action, holds dP about 0.23 cmH2O low.
    """
    spec = protocol.controller.model
    if spec == "auto":
        spec = "reference"
    Ts = 1.0 / protocol.loop_rate_hz
    if spec == "rig":
        props = draw_vessel(protocol.vessel, np.random.default_rng(0))
        r_vessel = poiseuille_resistance(
            props.passive_diameter_um, props.length_mm, protocol.rig.viscosity_Pa_s
        )
        return linear_model(protocol.rig, Ts, r_vessel)
    path = reference_model_path() if spec == "reference" else Path(spec)
    if not path.is_absolute() and Path(protocol.source).is_file():
        path = Path(protocol.source).parent / path
    return load_model(path).resample(Ts)


def protocol_design(protocol: Protocol, model: StateSpaceModel) -> Design:
    """MPC and observer for ``model`` per the protocol's controller section (``design``)."""
    cfg = protocol.controller
    weights = {
        key: value
        for key, value in (("Q_diagonal", cfg.Q_diagonal), ("R_diagonal", cfg.R_diagonal))
        if value != "authors"
    }
    kalman = tuple(None if v == "authors" else v for v in (cfg.kalman_Qn, cfg.kalman_Rn))
    return design(model, Hp=cfg.Hp, weights=weights, kalman=kalman)


def design_controller(protocol: Protocol, model: StateSpaceModel) -> tuple[MPCGains, np.ndarray]:
    """MPC gains and observer gain L of ``protocol_design``."""
    result = protocol_design(protocol, model)
    return result.gains, result.L


def gains_path(protocol: Protocol) -> Path | None:
    """The protocol's ``controller.gains`` file (relative to the protocol file), or None."""
    if protocol.controller.gains is None:
        return None
    path = Path(protocol.controller.gains)
    if not path.is_absolute() and Path(protocol.source).is_file():
        path = Path(protocol.source).parent / path
    return path


def resolve_design(protocol: Protocol, backend: str) -> Design:
    """The controller of a run: ``controller.gains`` when given, else designed from the
    protocol's model (``resolve_model``) and controller settings (``protocol_design``).

    Loaded gains must be for the protocol's ``loop_rate_hz`` and ``controller.Hp``; they carry
    their own model, weights and observer, so the protocol's ``model``, ``Q_diagonal``,
    ``R_diagonal``, ``kalman_Qn`` and ``kalman_Rn`` are then not used, and the file's kind and
    disturbance model rule (``control.kinds.resolve_kind``, ``run_settings``).
    """
    path = gains_path(protocol)
    if path is None:
        return protocol_design(protocol, resolve_model(protocol, backend))
    loaded = load_gains(path)
    if not math.isclose(loaded.rate_hz, protocol.loop_rate_hz, rel_tol=1e-9):
        raise InputError(
            f"controller.gains {path}: designed for {loaded.rate_hz:.6g} Hz but the protocol's "
            f"loop_rate_hz is {protocol.loop_rate_hz:.6g}; set loop_rate_hz: "
            f"{loaded.rate_hz:.6g} or redesign with elps-design --rate {protocol.loop_rate_hz:g}"
        )
    if loaded.Hp != protocol.controller.Hp:
        raise InputError(
            f"controller.gains {path}: horizon Hp = {loaded.Hp} but the protocol's controller.Hp "
            f"is {protocol.controller.Hp}; set controller.Hp: {loaded.Hp} or redesign with that Hp"
        )
    log.info("controller gains from %s (model, weights and observer as designed there)", path)
    return loaded


def default_run_dir(protocol: Protocol, root: Path = Path("runs")) -> Path:
    """A new timestamped directory under ``root`` named after the protocol."""
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    base = root / f"{stamp}_{protocol.name}"
    run_dir, i = base, 1
    while run_dir.exists():
        run_dir, i = base.with_name(f"{base.name}_{i}"), i + 1
    return run_dir


def _copy_tables(protocol: Protocol, run_dir: Path) -> None:
    """Copy CSV tables the protocol reads beside the run's protocol.yaml, same relative path,
    so that the run directory alone reproduces the protocol."""
    for stage in protocol.stages:
        for waveform in (stage.dP, stage.Pavg):
            if isinstance(waveform, Table) and not Path(waveform.file).is_absolute():
                target = run_dir / waveform.file
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(waveform.path, target)


def _live_camera(protocol: Protocol, backend: str) -> FrameSource | None:
    """The camera of a hardware run (``camera.source``), opened before anything moves.

    None without a camera and on the sim backend, whose simulated camera films in simulated
    time. On hardware, source 'sim' means no camera: the simulated camera exists only inside
    the sim backend (an emulator does not film), so the run has no video (a warning says so).
    """
    cam = protocol.camera
    if not cam.enabled:
        return None
    if backend == "sim":
        if cam.source != "sim":
            raise InputError(
                f"camera.source {cam.source!r}: the sim backend films with its simulated "
                "camera; use source 'sim' there (live cameras are for --backend uno32|link)"
            )
        return None
    if cam.source == "sim":
        log.warning(
            "backend %s: camera.source is 'sim', but the simulated camera exists only on the "
            "sim backend: the run has no video (set camera.source to a camera index, a "
            "stream URL or a video file)",
            backend,
        )
        return None
    protocol_file = Path(protocol.source)
    return open_frame_source(cam, protocol_file.parent if protocol_file.is_file() else None)


def _camera_geometry(source: FrameSource) -> dict[str, float]:
    """The frame rate and size a live camera delivers (they override the camera section's
    in the run's metadata and the stored video)."""
    return {"fps": source.fps, "width_px": source.width_px, "height_px": source.height_px}


@dataclass(frozen=True)
class SerialOptions:
    """How to reach a rig over a serial port (``uno32`` and ``link`` backends).

    port : the serial device (default: the protocol's ``port``).
    uno32_mode : firmware mode on the uno32 backend: 'c' (MPC on the board, the published
        set-up), 'i' or 'd' (host-side MPC through the open-loop modes; no valve switching).
    reset_wait_s : uno32: wait after opening the port while the board resets.
    timeout_s : longest wait for the next line/sample during a run before it is a fault.
    start_timeout_s : longest wait for the handshake and the first tick.
    realtime_priority : link: run the control loop under SCHED_FIFO at this priority
        (``elps.acquisition.hardware.scheduling``; needs the privilege); None: normal scheduling.
    """

    port: str | None = None
    uno32_mode: str = "c"
    reset_wait_s: float = 7.0
    timeout_s: float = 0.2
    start_timeout_s: float = 10.0
    realtime_priority: int | None = None


BACKENDS = ("sim", "uno32", "link")


def _check_port_opens(port: str, given: str) -> None:
    """Open and close the serial device ``port``, so that one that cannot be opened (a typo,
    an emulator no longer running, no permission) is refused before the run directory exists.
    The backend opens it again when the run starts; a uno32 board resets on each open, and
    its reset wait follows the second. ``given``: where the port came from, for the message."""
    try:
        serial.Serial(port).close()
    except (serial.SerialException, OSError) as exc:
        # pyserial repeats the OS error inside its own message; say it once
        reason = f"[Errno {exc.errno}] {os.strerror(exc.errno)}" if exc.errno else str(exc)
        raise InputError(
            f"{given} {port}: cannot open the serial device: {reason} (is the rig connected, "
            "or elps-emulate running? it prints its port)"
        ) from None


def _warn_leak_travel(protocol: Protocol, refs: References) -> None:
    travel_mm = leak_travel_mm(protocol.rig, refs.Pavg, refs.rate_hz)
    if travel_mm > protocol.rig.valve_toggle_mm:
        log.warning(
            "the simulated rig's leaks (rig.leak_resistance_Pa_s_per_m3 = %g) take about %.0f mm "
            "of plunger travel over this protocol. The valve rule (toggle at "
            "rig.valve_toggle_mm = %g mm after a zero crossing) does not take the drift back: "
            "beyond about that much, under flow, a stage can reach the stroke limit and the run "
            "stops at the interlock. Shorten the run, lower Pavg or raise the leak resistance",
            protocol.rig.leak_resistance_Pa_s_per_m3,
            travel_mm,
            protocol.rig.valve_toggle_mm,
        )


def _open_live(
    run_dir: Path, writer: RunWriter, live: bool, on_run_dir: Callable[[Path], None] | None
) -> LivePublisher | None:
    """The live feed of the run (``live.json`` in ``run_dir``) when ``live``, then
    ``on_run_dir(run_dir)``; if either fails, the run is finished as aborted (saying why)
    before the error goes on."""
    publisher = None
    try:
        publisher = LivePublisher.open(run_dir) if live else None
        if on_run_dir is not None:
            on_run_dir(run_dir)
    except BaseException as exc:
        if publisher is not None:
            publisher.close()
        reason = (
            INTERRUPTED
            if isinstance(exc, KeyboardInterrupt)
            else f"error before the first tick: {type(exc).__name__}: {exc}"
        )
        writer.finish("aborted", reason, ticks=0)
        raise
    return publisher


def acquire(
    protocol_path: str | Path,
    out: str | Path | None = None,
    *,
    seed: int | None = None,
    backend: str | None = None,
    realtime: bool = False,
    progress: bool = True,
    serial_options: SerialOptions | None = None,
    command_delay_ticks: int | None = None,
    live: bool = False,
    on_run_dir: Callable[[Path], None] | None = None,
) -> Acquisition:
    """Run a protocol and write its run directory.

    Everything that can be checked is checked before anything moves: the protocol, the
    seed, the serial port (opened and closed again), the model, the gains and the output
    directory; a refusal is an ``InputError`` and leaves no run directory.

    ``backend`` is 'sim' (default), 'uno32' (the original firmware) or 'link' (host control
    over the framed link protocol); the last two need ``serial_options.port``.
    ``command_delay_ticks`` = 1 on the sim backend reproduces the link's one-tick command
    delay in-process (the hardware backends set it themselves).

    ``live``: publish the run on a live feed (``elps.live``, ``live.json`` in the run dir) and
    apply the operator's commands (mark, hold, resume, next, abort; docs/live_feed.md); not
    on the uno32 backend, whose board runs a tick count fixed before the start.
    ``on_run_dir(run_dir)`` is called once the run directory (and ``live.json``) exist,
    before the first tick (a monitor is started there).
    """
    protocol_path = resolve_protocol_path(protocol_path)
    protocol = load_protocol(protocol_path)
    if seed is not None:
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise InputError(f"seed: expected a non-negative integer, got {seed!r}")
        protocol = protocol.model_copy(update={"seed": int(seed)})
    backend_name = backend or protocol.backend
    if backend_name not in BACKENDS:
        raise InputError(f"--backend {backend_name}: expected one of {', '.join(BACKENDS)}")
    opts = serial_options or SerialOptions()
    port = opts.port or protocol.port
    if backend_name != "sim" and not port:
        raise InputError(
            f"--port: the {backend_name} backend needs a serial port (e.g. /dev/ttyUSB0)"
        )
    if opts.realtime_priority is not None and backend_name != "link":
        raise InputError(
            f"realtime_priority: only the link backend runs its control loop under SCHED_FIFO; "
            f"expected None on the {backend_name} backend"
        )
    if backend_name == "uno32" and opts.uno32_mode not in ("c", "i", "d"):
        raise InputError(f"--uno32-mode {opts.uno32_mode}: expected c, i or d")
    if live and backend_name == "uno32":
        raise InputError(
            "--monitor: the uno32 backend cannot be steered live (the board runs a tick count "
            "fixed before the start, so hold and next cannot apply); use --backend link or sim"
        )
    controller_design = resolve_design(protocol, backend_name)
    gains_file = gains_path(protocol)
    # a gains file's kind and disturbance model rule over the protocol's (or are refused)
    loaded = controller_design if gains_file is not None else None
    gains_source = f"controller.gains {gains_file}"
    board_mpc = backend_name == "uno32" and opts.uno32_mode == "c"
    kind = resolve_kind(protocol.controller, board_mpc, loaded, gains_source)
    controller_cfg = run_settings(protocol.controller, loaded, gains_source)
    check_zeroing_backend(protocol.zeroing, board_mpc)
    if command_delay_ticks not in (None, 0, 1) or (command_delay_ticks and backend_name != "sim"):
        raise InputError(
            f"command_delay_ticks = {command_delay_ticks}: expected 0 or 1, on the sim backend"
        )
    if backend_name != "sim":
        _check_port_opens(port, "--port" if opts.port else f"{protocol.source}: port")
    model, gains, L = controller_design.model, controller_design.gains, controller_design.L
    refs = reference_arrays(protocol)
    run_dir = Path(out) if out is not None else default_run_dir(protocol)
    board: Uno32Port | None = None
    rig: Backend | None = None
    if backend_name == "sim":
        _warn_leak_travel(protocol, refs)
        rig = SimBackend(
            protocol.rig, protocol.vessel, protocol.camera, protocol.loop_rate_hz, protocol.seed
        )
        vessel_properties = rig.vessel.props.__dict__
        if command_delay_ticks:
            rig = CommandDelay(rig)
    elif backend_name == "link":
        rig = LinkBackend(
            port,
            protocol.rig,
            protocol.loop_rate_hz,
            timeout_s=opts.timeout_s,
            handshake_timeout_s=opts.start_timeout_s,
            realtime_priority=opts.realtime_priority,
        )
    else:
        board = Uno32Port(
            port,
            reset_wait_s=opts.reset_wait_s,
            timeout_s=opts.timeout_s,
            start_timeout_s=opts.start_timeout_s,
        )
        if opts.uno32_mode != "c":
            # the board also counts the zeroing's ticks before the first control tick
            n_board = len(refs.t_s) + zeroing_ticks(protocol.zeroing, protocol.loop_rate_hz)
            rig = Uno32Backend(board, n_board, protocol.loop_rate_hz, opts.uno32_mode)
    if backend_name != "sim":
        vessel_properties = None
    delay = rig.command_delay_ticks if rig is not None else 0
    if backend_name == "sim" and command_delay_ticks:
        delay = 1
    controller = build_controller(
        kind, controller_design, controller_cfg, delay, protocol.rig, backend_name != "sim"
    )
    controller, valve = compensate_switches(
        controller, kind, controller_cfg, protocol.rig, backend_name, model.Ts
    )
    cam = protocol.camera
    source = _live_camera(protocol, backend_name)
    record_video = cam.enabled and (backend_name == "sim" or source is not None)
    metadata = {
        "package_version": elps.__version__,
        "protocol_file": str(Path(protocol_path).resolve()),
        "protocol": resolved_config(protocol),
        "backend": backend_name,
        "port": port if backend_name != "sim" else None,
        "uno32_mode": opts.uno32_mode if backend_name == "uno32" else None,
        "command_delay_ticks": delay,
        "seed": protocol.seed,
        "live": live,
        "loop_rate_hz": protocol.loop_rate_hz,
        "n_ticks": len(refs.t_s),
        "duration_s": protocol.duration_s,
        "stages": [
            {"index": i, "name": s.name, "start_s": float(t0), "duration_s": s.duration_s}
            for i, (s, t0) in enumerate(zip(protocol.stages, protocol.stage_starts_s, strict=True))
        ],
        "model": model_to_dict(model),
        "controller": controller_metadata(kind, controller),
        "gains": {
            "Hp": gains.Hp,
            "Kca": gains.Kca,
            "Kcab": gains.Kcab,
            "K1": gains.K1,
            "L": L,
            "Q": gains.Q,
            "R": gains.R,
            "runs_on": "board (compiled in)" if rig is None else "host",
            "file": str(gains_file.resolve()) if gains_file is not None else None,
        },
        "vessel_properties": vessel_properties,
        **zeroing_metadata(protocol.zeroing),
        "camera": (
            {**cam.model_dump(), "readout_latency_s": FRAME_READOUT_S}
            if source is None
            else {**cam.model_dump(), **_camera_geometry(source)}
        )
        if record_video
        else None,
    }
    writer = RunWriter(
        run_dir,
        metadata,
        protocol.source_text,
        CONTROL_COLUMNS,
        rig.truth_columns if rig is not None else (),
        truth_transform=rig.truth_from_raw if rig is not None else None,
    )
    _copy_tables(protocol, run_dir)
    publisher = _open_live(run_dir, writer, live, on_run_dir)
    geometry = _camera_geometry(source) if source is not None else cam.model_dump()
    video = (
        VideoWriter(
            run_dir / "camera",
            geometry["fps"],
            geometry["width_px"],
            geometry["height_px"],
            cam.codec,
            segment_frames=max(1, round(cam.segment_s * geometry["fps"])),
        )
        if record_video
        else None
    )
    capture = None
    if source is not None:  # the capture thread records the live camera, not the loop
        table = writer.add_table("camera/frames", FRAME_COLUMNS, "camera frame times")
        clock = board.host_clock_s if board is not None else rig.host_clock_s
        capture, video = CaptureThread(source, FrameRecorder(video, table), clock), None
    log.info("run directory %s", run_dir)
    if rig is None:
        outcome = run_board_mpc(
            refs,
            board,
            writer,
            Hp=gains.Hp,
            u_limit_V=protocol.controller.u_limit_V,
            progress=progress,
            capture=capture,
        )
        return Acquisition(run_dir, outcome)
    rig = with_zeroing(rig, protocol.zeroing, protocol.loop_rate_hz, writer)
    outcome = run_protocol(
        refs,
        rig,
        controller,
        writer,
        safety=protocol.safety,
        moving_average_samples=protocol.controller.moving_average_samples,
        # the firmware's open-loop modes cannot switch the valve
        valve_toggle_mm=math.inf if backend_name == "uno32" else protocol.rig.valve_toggle_mm,
        valve=valve,
        video=video,
        realtime=realtime,
        progress=progress,
        command_delay_ticks=delay,
        capture=capture,
        live=publisher,
    )
    return Acquisition(run_dir, outcome)
