"""Configuration sections of a protocol that parametrise the rig, vessel, camera, controller
and safety interlocks.

Each section is a pydantic model that refuses unknown keys, so a typo in a protocol is an
error rather than a silently ignored setting. Defaults describe the published rig (see
DESIGN.md, physics sheet) and are calibrated against the authors' identified model.
The stage/waveform schema that uses these sections lives in ``elps.acquisition.protocol``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PositiveFloat,
    PositiveInt,
    ValidationInfo,
    model_validator,
)

from elps.acquisition.control.offset_free import DEFAULT_DISTURBANCE_QN
from elps.acquisition.waveforms import field_error
from elps.errors import InputError
from elps.rundir import read_metadata
from elps.scale import load_scale


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RigConfig(_Section):
    """Simulated rig: stages, syringes, valve, fluid path, sensors, DAC and device clock.

    The hydraulic defaults are ``elps.acquisition.sim.calibration.fit_rig`` fitted to the
    authors' identified model (servo gain held at 20 mm/s per V), rounded to 3 digits.
    """

    servo_gain_mm_s_per_V: tuple[PositiveFloat, PositiveFloat] = (20.0, 20.0)
    servo_time_constant_s: PositiveFloat = 7.7e-4
    stiction_mm_s: float = Field(0.0, ge=0, description="commanded speeds below this stall")
    cogging_fraction: float = Field(0.0, ge=0, lt=1, description="velocity ripple amplitude")
    cogging_pitch_mm: PositiveFloat = 1.0
    plunger_area_mm2: PositiveFloat = 1.67
    stroke_mm: PositiveFloat = 60.0
    side_compliance_m3_per_Pa: tuple[PositiveFloat, PositiveFloat] = (4.27e-12, 3.82e-12)
    syringe_compliance_m3_per_Pa: PositiveFloat = 2.71e-14
    tubing_inertance_Pa_s2_per_m3: PositiveFloat = 2.78e9
    tubing_resistance_Pa_s_per_m3: PositiveFloat = 1.0e11
    pipette_resistance_Pa_s_per_m3: PositiveFloat = 4.83e10
    leak_resistance_Pa_s_per_m3: PositiveFloat = 7.0e13
    valve_toggle_mm: PositiveFloat = 15.0
    valve_switch_time_s: float = Field(0.02, ge=0)
    sensor_range_psi: PositiveFloat = 1.0
    sensor_noise_counts: float = Field(1.5, ge=0)
    sensor_offset_cmH2O: tuple[float, float] = Field(
        (0.0, 0.0), description="each sensor reads this much above the true pressure, cmH2O"
    )
    sensor_drift_cmH2O_per_s: tuple[float, float] = Field(
        (0.0, 0.0), description="each sensor's offset grows by this per second of true time"
    )
    encoder_resolution_um: PositiveFloat = 0.5
    dac_bits: PositiveInt = 16
    dac_range_V: PositiveFloat = 10.0
    device_clock_offset_s: float = 12.5
    device_clock_drift_ppm: float = 50.0
    transport_latency_s: float = Field(0.0005, ge=0)
    transport_jitter_s: float = Field(0.0002, ge=0)
    viscosity_Pa_s: PositiveFloat = 0.69e-3
    density_kg_m3: PositiveFloat = 993.0


class VesselConfig(_Section):
    """Simulated rat thoracic duct segment; ``variability`` spreads vessels of a cohort by seed."""

    passive_diameter_um: PositiveFloat = Field(680.0, description="inner, at Pavg = 3 cmH2O")
    length_mm: PositiveFloat = Field(5.0, description="free length between pipette tips")
    wall_thickness_um: PositiveFloat = 40.0
    distensibility_per_cmH2O: float = Field(0.03, ge=0)
    tone_fraction: float = Field(0.08, ge=0, lt=1, description="basal constriction of passive D")
    contraction_fraction: float = Field(0.15, ge=0, lt=1, description="ESD/EDD = 1 - this")
    frequency_per_min: PositiveFloat = Field(6.0, description="at Pavg = 3 cmH2O, no shear")
    frequency_per_min_per_cmH2O: float = 0.8
    shear_inhibition_dyn_cm2: PositiveFloat = Field(0.4, description="shear that stops pumping")
    shear_dilation_fraction: float = Field(0.18, ge=0, description="tone lost at full shear")
    shear_time_constant_s: PositiveFloat = 20.0
    contraction_time_s: PositiveFloat = 0.8
    relaxation_time_s: PositiveFloat = 2.0
    variability: float = Field(0.1, ge=0, lt=0.5, description="relative spread across seeds")
    conduction_velocity_mm_s: PositiveFloat | None = Field(
        None, description="speed of the contraction wave along the vessel; None: all at once"
    )
    pacemaker_position: float | None = Field(
        None, ge=0, le=1, description="wave origin, fraction of length from x = 0; None: seeded"
    )


class CameraConfig(_Section):
    """The camera (simulated, or a live source on the hardware backends) and the stored video.

    ``source`` says what films: 'sim' (the simulated camera; only the sim backend has one, so
    a hardware run with 'sim' has no video), a camera's device index (0, 1, ...) or device
    path (/dev/video0), a stream URL (rtsp://...) or a video file replayed as a camera
    (relative to the protocol file); see ``hardware.capture``. A live source is asked
    for ``fps``, ``width_px`` and ``height_px`` and stores what it delivers; ``um_per_px``,
    ``codec`` and ``segment_s`` apply to every source, the other fields to the simulated one.
    """

    enabled: bool = True
    source: Annotated[int, Field(strict=True, ge=0)] | str = "sim"
    fps: PositiveFloat = 30.0
    width_px: PositiveInt = 640
    height_px: PositiveInt = 480
    um_per_px: PositiveFloat = Field(
        2.0, description="µm per pixel, or the path of a scale file from elps-calibrate-scale"
    )
    um_per_px_file: str | None = Field(
        None, description="the scale file um_per_px was read from (absolute once resolved)"
    )
    vessel_axis: Literal["horizontal", "vertical"] = "horizontal"
    noise_sigma: float = Field(3.0, ge=0, description="grey levels")
    blur_sigma_px: float = Field(1.0, ge=0)
    illumination_gradient: float = Field(0.15, ge=0, lt=1)
    drift_um_per_min: float = Field(3.0, ge=0)
    lumen_texture: float = Field(6.0, ge=0, description="grey levels")
    clock_offset_s: float = -3.2
    clock_drift_ppm: float = 100.0
    jitter_s: float = Field(0.002, ge=0)
    drop_probability: float = Field(0.002, ge=0, lt=1)
    codec: Literal["Y800", "HFYU", "FFV1", "MJPG"] = "Y800"
    segment_s: PositiveFloat = 60.0

    @model_validator(mode="before")
    @classmethod
    def _scale_from_file(cls, data: Any, info: ValidationInfo) -> Any:
        """``um_per_px: FILE`` (relative to the protocol file) reads the value from a scale
        calibration file (``elps.scale``); the resolved section keeps both the value and the
        file's absolute path in ``um_per_px_file``, so that it parses back the same."""
        if not isinstance(data, dict):
            return data
        given = data.get("um_per_px")
        file = data.get("um_per_px_file")
        if isinstance(given, str):
            if file is not None and file != given:
                raise field_error(
                    "um_per_px",
                    f"the file {given!r} and um_per_px_file {file!r}; expected one of the two",
                )
            file, given = given, None
        if file is None:
            return data
        if not isinstance(file, str) or not file:
            raise field_error("um_per_px_file", f"got {file!r}; expected the path of a file")
        base_dir = Path((info.context or {}).get("base_dir") or Path.cwd())
        path = (base_dir / file).resolve()
        try:
            scale = load_scale(path)
        except InputError as exc:
            raise field_error("um_per_px", str(exc)) from None
        if given is not None and not (
            isinstance(given, int | float) and math.isclose(given, scale.um_per_px, rel_tol=1e-12)
        ):
            raise field_error(
                "um_per_px",
                f"{given!r} but the scale file {path} says {scale.um_per_px!r}; expected one of "
                "the two (um_per_px: FILE reads the value from the file)",
            )
        return {**data, "um_per_px": scale.um_per_px, "um_per_px_file": str(path)}


class ControllerConfig(_Section):
    """The control law (``kind``), its plant model, horizon, weights and observer.

    ``kind``: 'paper' (the paper's MPC and observer, Eqs. 2-8), 'offset_free' (the same cost on
    a disturbance-augmented model, ``control.offset_free``), 'constrained' (offset-free with
    the limits below, a QP solved each tick, ``control.constrained``) or 'auto': offset_free
    where the host runs the loop, paper on the uno32 board (mode c), which runs only the
    paper's law.
    """

    kind: Literal["auto", "paper", "offset_free", "constrained"] = "auto"
    disturbance: Literal["input", "output"] = Field(
        "input", description="offset_free: constant offset on each drive (V) or each output"
    )
    disturbance_Qn: PositiveFloat = Field(
        DEFAULT_DISTURBANCE_QN,
        description="offset_free: random-walk covariance of the disturbance per tick (V^2 for "
        "an input disturbance, cmH2O^2 for an output one)",
    )

    model: str = Field(
        "auto",
        description=(
            "'reference' (the authors' identified model), 'rig' (the simulated rig's own "
            "small-signal model), a model JSON path, or 'auto': 'reference' on every backend"
        ),
    )
    gains: str | None = Field(None, description="gains.json from elps-design, optional")
    Hp: PositiveInt = 5
    Q_diagonal: list[tuple[float, float]] | Literal["authors"] = "authors"
    R_diagonal: list[tuple[float, float]] | Literal["authors"] = "authors"
    kalman_Qn: float | Literal["authors"] = "authors"
    kalman_Rn: tuple[float, float] | Literal["authors"] = "authors"
    moving_average_samples: PositiveInt = 7
    u_limit_V: PositiveFloat = 10.0
    du_limit_V: PositiveFloat | None = Field(
        None, description="constrained: largest change of a drive voltage per tick, V"
    )
    stage_limit_mm: PositiveFloat | None = Field(
        29.0, description="constrained: keep both stages within this of centre, mm"
    )
    pressure_soft_limit_cmH2O: PositiveFloat | None = Field(
        55.0, description="constrained: soft bound on the predicted |P1|, |P2|, cmH2O"
    )
    qp_time_budget_s: PositiveFloat | Literal["auto"] | None = Field(
        "auto",
        description="constrained: longest QP solve before the run stops in its safe state; "
        "'auto': half the loop period on hardware, none on the sim backend",
    )
    valve_compensation: Literal["auto", "none", "feedforward"] = Field(
        "auto",
        description="valve switches: 'feedforward' toggles on a tick scheduled ahead and adds "
        "the switch feedforward around it (control.valve_switch); 'auto': feedforward for "
        "offset_free and constrained on the sim and link backends, none otherwise",
    )


class SafetyConfig(_Section):
    """Interlocks and protocol limits (the firmware's defaults)."""

    stroke_limit_mm: PositiveFloat = 30.0
    pressure_limit_cmH2O: PositiveFloat = 60.0
    max_waveform_hz: PositiveFloat = 5.0


class ZeroingConfig(_Section):
    """Zeroing of the pressure sensors before the first control tick
    (``elps.acquisition.zeroing``; docs/protocols.md, "Sensor zeroing").

    ``enabled``: with both drives at 0 V and the valve released, read p1 and p2 for
    ``duration_s`` while both sides are open to ``level_cmH2O``; refuse the run if a reading
    is unstable (its scatter about a fitted line above ``max_std_cmH2O``, or that line moving
    by more than ``max_drift_cmH2O`` over the window) or its offset (mean - level) is larger
    than ``max_offset_cmH2O``; otherwise subtract the offsets from every reading of the run.
    ``offsets_cmH2O`` (or ``offsets_from``, a run directory whose zeroing measured them,
    relative to the protocol file) applies stored offsets without measuring.
    """

    enabled: bool = False
    duration_s: float = Field(2.0, ge=0.1, le=600, description="how long to read, s")
    level_cmH2O: float = Field(0.0, description="the level both sides are open to, cmH2O")
    max_std_cmH2O: PositiveFloat = 0.1
    max_drift_cmH2O: PositiveFloat = 0.1
    max_offset_cmH2O: PositiveFloat = 5.0
    offsets_cmH2O: tuple[float, float] | None = Field(
        None, description="stored offsets of p1, p2 to subtract without measuring, cmH2O"
    )
    offsets_from: str | None = Field(
        None, description="a run directory (or its metadata.json) whose measured offsets to use"
    )

    @model_validator(mode="after")
    def _one_source(self, info: ValidationInfo) -> ZeroingConfig:
        if self.enabled and (self.offsets_cmH2O is not None or self.offsets_from is not None):
            key = "offsets_cmH2O" if self.offsets_cmH2O is not None else "offsets_from"
            raise field_error(
                key,
                "stored offsets given while enabled: true measures them; expected one of the "
                "two (enabled: false to apply stored offsets)",
            )
        if self.offsets_from is not None:
            base_dir = Path((info.context or {}).get("base_dir") or Path.cwd())
            path = (base_dir / self.offsets_from).resolve()
            try:
                offsets = offsets_of_run(path)
            except InputError as exc:
                raise field_error("offsets_from", str(exc)) from None
            if self.offsets_cmH2O is not None and not np.allclose(
                self.offsets_cmH2O, offsets, rtol=0, atol=1e-9
            ):
                raise field_error(
                    "offsets_cmH2O",
                    f"{list(self.offsets_cmH2O)} but offsets_from {path} holds "
                    f"{list(offsets)}; expected one of the two",
                )
            # the resolved form names the file and carries the values it held
            object.__setattr__(self, "offsets_from", str(path))
            object.__setattr__(self, "offsets_cmH2O", offsets)
        if self.offsets_cmH2O is not None:
            worst = max(abs(v) for v in self.offsets_cmH2O)
            if not np.isfinite(worst) or worst > self.max_offset_cmH2O:
                raise field_error(
                    "offsets_cmH2O",
                    f"{list(self.offsets_cmH2O)} cmH2O; expected finite offsets of at most "
                    f"max_offset_cmH2O = {self.max_offset_cmH2O:g} cmH2O",
                )
        return self


def offsets_of_run(path: Path) -> tuple[float, float]:
    """The sensor offsets (p1, p2; cmH2O) a run's zeroing measured: ``path`` is its run
    directory or its metadata.json. InputError naming the file if it has none."""
    run_dir = path.parent if path.name == "metadata.json" else path
    metadata = read_metadata(run_dir)
    offsets = metadata.get("sensor_offsets_cmH2O")
    if (
        not isinstance(offsets, list)
        or len(offsets) != 2
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in offsets)
    ):
        raise InputError(
            f"{run_dir / 'metadata.json'}: sensor_offsets_cmH2O is {offsets!r}; expected the "
            "two offsets (cmH2O) of a run that zeroed its sensors (zeroing.enabled: true)"
        )
    return float(offsets[0]), float(offsets[1])
