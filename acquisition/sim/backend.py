"""The simulated rig backend (``--backend sim``): rig hydraulics, vessel and camera together.

Time runs on the simulator's true clock: tick k happens at k * tick_s where tick_s is the
loop period as the device's drifting clock sees it. The device stamps readings with its own
clock (offset and drift), the host receives them after a transport latency with jitter, and
the camera stamps frames with its own clock; the truth tables keep the true times so that
synchronisation can be checked.
"""

from __future__ import annotations

import numpy as np

from elps.acquisition.backend import Backend, CameraFrame, RigReading
from elps.acquisition.config import CameraConfig, RigConfig, VesselConfig
from elps.acquisition.sim.camera import SimCamera, axial_positions_mm
from elps.acquisition.sim.rig import (
    N_STATES,
    P1,
    P2,
    PS1,
    PS2,
    VL1,
    VL2,
    X1,
    X2,
    SimRig,
)
from elps.acquisition.sim.vessel import SimVessel, draw_vessel
from elps.rundir import Column
from elps.units import DYN_CM2_PER_PA, M3_PER_UL, M_PER_MM, M_PER_UM, PA_PER_CMH2O

# A frame reaches the host after its exposure, sensor readout and USB transfer.
FRAME_READOUT_S = 0.012
FRAME_READOUT_JITTER_S = 0.001

TRUTH_COLUMNS = (
    Column("t_true_s", "s", "true time of the tick"),
    Column("P1", "cmH2O", "true pressure, side 1"),
    Column("P2", "cmH2O", "true pressure, side 2"),
    Column("dP", "cmH2O", "true P1 - P2"),
    Column("Pavg", "cmH2O", "true (P1 + P2) / 2"),
    Column("Q_vessel", "uL/min", "true mean flow through the vessel, side 1 to side 2"),
    Column("inner_diameter", "um", "true inner diameter"),
    Column("outer_diameter", "um", "true outer diameter"),
    Column("vessel_volume", "uL", "luminal volume"),
    Column("tau_w", "dyn/cm2", "Poiseuille wall shear stress (Eq. 11) at the true flow"),
    Column("x1", "mm", "true stage 1 position"),
    Column("x2", "mm", "true stage 2 position"),
    Column("displaced_volume", "uL", "volume pushed in by both plungers"),
    Column("stored_volume", "uL", "volume in compliances plus leaked"),
    Column("vessel_share", "1", "fraction of the P1-P2 drop across the vessel"),
    Column("contraction_count", "1", "contractions started so far"),
    Column("valve_switching", "1", "1 while the valve moves"),
)

FRAME_TRUTH_COLUMNS = (
    Column("frame_index", "1", "camera frame counter"),
    Column("t_true_s", "s", "true exposure time"),
    Column("outer_diameter", "um", "true outer diameter at exposure (travelling wave: median)"),
    Column("inner_diameter", "um", "true inner diameter at exposure (travelling wave: median)"),
    Column("dropped", "1", "1 when the frame never reached the host"),
)


class SimBackend(Backend):
    """Simulated rig, vessel and camera. ``seed`` selects the vessel and all noise."""

    name = "sim"
    truth_columns = TRUTH_COLUMNS
    frame_truth_columns = FRAME_TRUTH_COLUMNS

    def __init__(
        self,
        rig: RigConfig,
        vessel: VesselConfig,
        camera: CameraConfig,
        loop_rate_hz: float,
        seed: int,
    ) -> None:
        seq = np.random.SeedSequence(seed)
        vessel_seq, rig_seq, cam_seq = seq.spawn(3)
        self.tick_s = 1.0 / (loop_rate_hz * (1 + rig.device_clock_drift_ppm * 1e-6))
        vessel_rng = np.random.default_rng(vessel_seq)
        self.vessel = SimVessel(draw_vessel(vessel, vessel_rng), vessel_rng, rig.viscosity_Pa_s)
        self.rig = SimRig(
            rig, self.tick_s, self.vessel.resistance_Pa_s_per_m3(), np.random.default_rng(rig_seq)
        )
        self.camera = SimCamera(camera, np.random.default_rng(cam_seq)) if camera.enabled else None
        # a travelling wave is filmed column by column: the vessel's diameter at each
        # column's axial position, the field of view centred on the vessel's middle
        self._columns_mm = None
        if self.camera is not None and np.isfinite(self.vessel.props.conduction_velocity_mm_s):
            self._columns_mm = axial_positions_mm(camera, self.vessel.props.length_mm)
        self._cfg = rig
        self._tick = 0
        self._host_rng = np.random.default_rng(rig_seq.spawn(1)[0])
        self._host_time_s = 0.0
        self._frames: list = []
        self._frame_truth: list[np.ndarray] = []
        self._open_level_cmH2O: float | None = None
        self._latency: list[float] = []
        self._latency_next = 0
        self._update_vessel_cache()
        self._volume0 = self._volume
        self._diameters = (self.vessel.outer_diameter_um(), self.vessel.inner_diameter_um)

    @property
    def t_true_s(self) -> float:
        """True time of the current tick."""
        return self._tick * self.tick_s

    def _update_vessel_cache(self) -> None:
        v = self.vessel
        self._r_vessel = v.resistance_Pa_s_per_m3()
        self._r_path = 2 * self._cfg.pipette_resistance_Pa_s_per_m3 + self._r_vessel
        self._volume = v.volume_m3()

    def _reading(self) -> RigReading:
        if self._latency_next >= len(self._latency):
            cfg = self._cfg
            jitter = np.abs(self._host_rng.normal(0, cfg.transport_jitter_s, 4096))
            self._latency = (cfg.transport_latency_s + jitter).tolist()
            self._latency_next = 0
        self._host_time_s = self.t_true_s + self._latency[self._latency_next]
        self._latency_next += 1
        return self.rig.read(self.t_true_s)

    def open(self) -> RigReading:
        """Settle the vessel at rest (zero pressure) and return the first reading."""
        return self._reading()

    def open_sides_to(self, level_cmH2O: float | None) -> None:
        """Open both sides to a reservoir at ``level_cmH2O`` (the set-up of the sensor
        zeroing, ``elps.acquisition.zeroing``), from now until called with None: each tick
        ends with P1 = P2 = the level (``SimRig.hold_sides_at``). Without it the closed
        sides would not stay at the level at 0 V (the vessel settles, filling them)."""
        self._open_level_cmH2O = level_cmH2O
        if level_cmH2O is not None:
            self.rig.hold_sides_at(level_cmH2O)

    def host_time_s(self) -> float:
        """Simulated host receive time of the last reading (s)."""
        return self._host_time_s

    def step(self, drive_V: np.ndarray, valve_on: bool) -> RigReading:
        """Advance the vessel, the hydraulics and the camera by one tick."""
        dt = self.tick_s
        p1, p2 = self.rig.true_pressures_cmH2O()
        v0 = self._volume
        d_before = self._diameters
        self.vessel.step(dt, 0.5 * (p1 + p2), self.rig.path_flow_m3_s(self._r_path))
        self._update_vessel_cache()
        w = (self._volume - v0) / dt
        self.rig.advance(self.rig.dac(drive_V), valve_on, w, self._r_path)
        if self._open_level_cmH2O is not None:
            self.rig.hold_sides_at(self._open_level_cmH2O)
        t0 = self.t_true_s
        self._tick += 1
        if self.camera is not None:
            self._diameters = (self.vessel.outer_diameter_um(), self.vessel.inner_diameter_um)
            self._expose(t0, d_before, self._diameters)
        return self._reading()

    def _expose(self, t0: float, d0: tuple[float, float], d1: tuple[float, float]) -> None:
        cam = self.camera
        t1 = t0 + self.tick_s
        while cam.next_exposure_true_s < t1:
            t = cam.next_exposure_true_s
            a = (t - t0) / self.tick_s
            if self._columns_mm is None:
                outer = d0[0] + a * (d1[0] - d0[0])
                inner = d0[1] + a * (d1[1] - d0[1])
                frame = cam.capture(t, outer, inner)
            else:
                outer_along = self.vessel.outer_diameter_along_um(self._columns_mm, t)
                inner_along = self.vessel.inner_diameter_along_um(self._columns_mm, t)
                frame = cam.capture(t, outer_along, inner_along)
                # the truth of one diameter per frame: what scan lines across the whole
                # field of view give, the median over its columns
                outer, inner = float(np.median(outer_along)), float(np.median(inner_along))
            self._frame_truth.append(
                np.array([frame.frame_index, t, outer, inner, float(frame.dropped)])
            )
            if not frame.dropped:
                readout = FRAME_READOUT_S + abs(self._host_rng.normal(0, FRAME_READOUT_JITTER_S))
                self._frames.append((frame, t + readout))

    def take_frames(self) -> list[tuple[CameraFrame, float]]:
        """(frame, host arrival time in s) exposed since the last call, dropped ones excluded."""
        out, self._frames = self._frames, []
        return out

    def take_frame_truth(self) -> list[np.ndarray]:
        """True diameters of every exposure since the last call, dropped frames included."""
        out, self._frame_truth = self._frame_truth, []
        return out

    def truth_row(self) -> list[float]:
        """The raw simulator state at the current tick; ``truth_from_raw`` turns blocks of
        these into ``TRUTH_COLUMNS`` (vectorised, off the per-tick path)."""
        v = self.vessel
        return [
            self.t_true_s,
            *self.rig.state.tolist(),
            v.inner_diameter_um,
            self._volume,
            self._r_vessel,
            self._r_path,
            v.contraction_count,
            1.0 if self.rig.switching else 0.0,
        ]

    def truth_from_raw(self, raw: np.ndarray) -> np.ndarray:
        """``TRUTH_COLUMNS`` from an (n, 19) block of ``truth_row`` records."""
        t, state = raw[:, 0], raw[:, 1 : 1 + N_STATES]
        d, volume, r_vessel, r_path, count, switching = raw[:, 1 + N_STATES :].T
        p1, p2 = state[:, P1] / PA_PER_CMH2O, state[:, P2] / PA_PER_CMH2O
        q = (state[:, P1] - state[:, P2]) / r_path
        cfg = self._cfg
        Cs, (C1, C2) = cfg.syringe_compliance_m3_per_Pa, cfg.side_compliance_m3_per_Pa
        stored = (
            C1 * state[:, P1]
            + C2 * state[:, P2]
            + Cs * (state[:, PS1] + state[:, PS2])
            + state[:, VL1]
            + state[:, VL2]
        )
        area = cfg.plunger_area_mm2 * M_PER_MM**2
        mu = self.vessel.viscosity_Pa_s
        return np.column_stack(
            [
                t,
                p1,
                p2,
                p1 - p2,
                0.5 * (p1 + p2),
                q / M3_PER_UL * 60.0,
                d,
                np.sqrt(d**2 + 4 * self.vessel.props.wall_area_um2 / np.pi),
                volume / M3_PER_UL,
                32 * mu * q / (np.pi * (d * M_PER_UM) ** 3) * DYN_CM2_PER_PA,
                state[:, X1] / M_PER_MM,
                state[:, X2] / M_PER_MM,
                area * (state[:, X1] + state[:, X2]) / M3_PER_UL,
                (stored + volume - self._volume0) / M3_PER_UL,
                r_vessel / r_path,
                count,
                switching,
            ]
        )

    def safe_state(self) -> None:
        """The simulated drives go to 0 V and the valve is released at the next advance."""
        self.rig.valve_on = False
