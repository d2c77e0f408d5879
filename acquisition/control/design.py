"""Controller design from a plant model: what ``elps-design`` does.

``design`` resamples a model (Eq. 1) to the control-loop rate (exact zero-order hold) and
computes the paper's MPC gains (Eqs. 2-7: Kca, Kcab, K, K1 over the horizon Hp) and the
steady-state Kalman predictor gain L of the observer (Eq. 8). The defaults are the authors'
settings: Hp = 5, their ramped Q_i and identity R_i (read from the model JSON's
``mpc_design_used_by_authors`` when present, else from the reference model's) and their noise
covariances Qn = 1e-2 I2, Rn = 1e-3 diag(0.1413, 0.1413).

Every design has a ``kind`` (``control.kinds``): ``paper`` (those gains as they are),
``offset_free`` (the same model, horizon, weights and noise on a disturbance-augmented model,
``control.offset_free``, with its ``disturbance`` model and random-walk covariance
``disturbance_Qn``) or ``constrained`` (offset-free under the protocol's limits, a QP each tick,
``control.constrained``). The paper gains are the base of every kind.

A design is stored as ``gains.json`` (``save_gains`` / ``load_gains``; a protocol runs with it
through ``controller.gains``), as the original firmware's C header (``control.c_header``: the
paper law, which is what the board runs) and, for ``offset_free``, as the offset-free law's C
header and one tick in C (``write_offset_free_c``, ``control.offset_free_c``). ``preview``
runs the design's kind on a protocol in the simulator through
``elps.acquisition.session.acquire`` (``preview_protocol`` checks that protocol beforehand) and
``preview_figure`` plots that run.

gains.json layout (JSON object; matrices as lists of rows)::

    format: "elps-gains", format_version: 1, package_version
    rate_hz         loop rate the gains are for (Hz) = 1 / model.Ts_s
    Hp              prediction horizon (samples)
    model           the plant at rate_hz, reference model layout (model_to_dict)
    Kca (Hp p, n), Kcab (Hp p, Hp m), K (Hp m, Hp p), K1 (m, Hp p)   Eqs. 5-7
    L (n, p)        observer gain, Eq. 8
    Q (Hp p, Hp p), R (Hp m, Hp m)   weights of Eq. 4
    kalman_Qn (m, m), kalman_Rn (p, p)   noise covariances behind L (cmH2O^2 for Rn)
    kind            "paper", "offset_free" or "constrained" (absent in older files: paper)
    disturbance, disturbance_Qn   offset_free and constrained: the disturbance model
                    ("input" or "output") and its random-walk covariance per tick
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

import elps
from elps.acquisition.control.c_header import FirmwareGains, write_header
from elps.acquisition.control.kinds import KINDS
from elps.acquisition.control.model import StateSpaceModel, model_to_dict
from elps.acquisition.control.mpc import (
    AUTHORS_KALMAN_QN,
    AUTHORS_KALMAN_RN,
    MPCController,
    MPCGains,
    authors_weights,
    design_mpc,
    kalman_predictor_gain,
    prediction_matrices,
)
from elps.acquisition.control.offset_free import (
    DEFAULT_DISTURBANCE_QN,
    DEFAULT_FILTER_SAMPLES,
    DISTURBANCE_MODELS,
    OffsetFreeDesign,
    offset_free_from,
)
from elps.acquisition.control.offset_free_c import write_c_reference
from elps.acquisition.protocol import (
    Protocol,
    load_protocol,
    parse_protocol,
    protocol_path,
    resolved_config,
)
from elps.errors import InputError
from elps.files import read_json, read_text
from elps.rundir import write_json_atomic

log = logging.getLogger(__name__)

GAINS_FORMAT = "elps-gains"
GAINS_FORMAT_VERSION = 1
WEIGHT_KEYS = ("Q_diagonal", "R_diagonal", "Q_diagonal_ramps", "R_diagonal_ramps")
KALMAN_KEYS = ("kalman_Qn", "kalman_Rn")
PREVIEW_SETTLE_S = 1.0
"""The preview's RMS errors leave out the first second (the observer's start)."""


@dataclass(frozen=True, eq=False)
class Design:
    """An MPC design (Eqs. 2-7) with its observer (Eq. 8).

    gains : MPC gains; ``gains.model`` is the plant at the loop rate.
    L : (n, p) Kalman predictor gain.
    Qn : (m, m) process-noise covariance (noise entering through H) behind L.
    Rn : (p, p) measurement-noise covariance behind L, cmH2O^2.
    kind : the control law a run of this design uses: "paper", "offset_free", "constrained".
    disturbance, disturbance_Qn : offset_free and constrained: the disturbance model ("input"
        or "output") and its random-walk covariance per tick (V^2 resp. cmH2O^2).
    """

    gains: MPCGains
    L: np.ndarray
    Qn: np.ndarray
    Rn: np.ndarray
    kind: str = "paper"
    disturbance: str = "input"
    disturbance_Qn: float = DEFAULT_DISTURBANCE_QN

    @property
    def model(self) -> StateSpaceModel:
        """The plant model at the loop rate."""
        return self.gains.model

    @property
    def rate_hz(self) -> float:
        """The loop rate the gains are for, Hz."""
        return 1.0 / self.gains.model.Ts

    @property
    def Hp(self) -> int:
        """Prediction horizon, samples."""
        return self.gains.Hp

    def controller(self, u_limit_V: float = 10.0) -> MPCController:
        """A fresh per-tick controller running these gains."""
        return MPCController(self.gains, self.L, u_limit_V)

    def firmware(self) -> FirmwareGains:
        """The matrices the original firmware compiles in (G, H, C, L, Kca, K1)."""
        return FirmwareGains.from_design(self.gains, self.L)

    def offset_free(self) -> OffsetFreeDesign:
        """The offset-free law on these gains with this design's disturbance model (the law of
        'offset_free', and the cost of 'constrained') for outputs averaged over
        ``DEFAULT_FILTER_SAMPLES`` ticks (a run builds it for its protocol's
        ``controller.moving_average_samples``, ``control.kinds``); InputError if it cannot be
        designed."""
        return offset_free_from(self, {"disturbance": self.disturbance, "Qd": self.disturbance_Qn})


def _diagonals(name: str, value: Any, Hp: int, size: int) -> list[np.ndarray]:
    try:
        rows = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        rows = None
    if rows is None or rows.shape != (Hp, size):
        raise InputError(
            f"weights {name}: expected Hp = {Hp} per-step diagonals of {size} values "
            f"(a list of {Hp} lists), got {value!r}"
        )
    return [np.diag(row) for row in rows]


def _weights(
    model: StateSpaceModel, Hp: int, weights: Mapping[str, Any] | None
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Q_1..Q_Hp, R_1..R_Hp from ``weights`` (see ``design``)."""
    weights = {} if weights is None else weights
    if not isinstance(weights, Mapping):
        raise InputError(f"weights: expected a mapping with keys {WEIGHT_KEYS}, got {weights!r}")
    unknown = sorted(set(weights) - set(WEIGHT_KEYS) - {"Hp", "rule"})
    if unknown:
        raise InputError(
            f"weights: unknown key(s) {', '.join(unknown)}; expected {', '.join(WEIGHT_KEYS)}"
        )
    if "Hp" in weights and weights["Hp"] != Hp:
        raise InputError(f"weights: Hp = {weights['Hp']!r} but the design's horizon is Hp = {Hp}")
    if "Q_diagonal_ramps" in weights:
        spec: Any = weights
    elif "R_diagonal_ramps" in weights:
        raise InputError("weights: R_diagonal_ramps needs Q_diagonal_ramps beside it")
    else:
        spec = model.meta.get("mpc_design_used_by_authors")
    Q, R = authors_weights(Hp, spec if isinstance(spec, dict) else None)
    if "Q_diagonal" in weights:
        Q = _diagonals("Q_diagonal", weights["Q_diagonal"], Hp, model.p)
    if "R_diagonal" in weights:
        R = _diagonals("R_diagonal", weights["R_diagonal"], Hp, model.m)
    return Q, R


def _covariance(name: str, value: Any, size: int) -> np.ndarray:
    """A (size, size) covariance from a number q (q I), ``size`` diagonal values or a matrix."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"kalman {name}: expected numbers, got {value!r}") from None
    if a.ndim == 0:
        return float(a) * np.eye(size)
    return np.diag(a) if a.ndim == 1 else a


def _kind_settings(kind: Any, disturbance: Any, disturbance_Qn: Any, source: str) -> None:
    """Refuse a kind or disturbance setting that is not one (``source`` names where it came
    from: 'kind' for an argument, '<file>: kind' for a gains file)."""
    if kind not in KINDS:
        raise InputError(f"{source}: expected one of {', '.join(KINDS)}, got {kind!r}")
    where = source.removesuffix("kind")
    if disturbance not in DISTURBANCE_MODELS:
        raise InputError(
            f"{where}disturbance: expected one of {', '.join(DISTURBANCE_MODELS)}, "
            f"got {disturbance!r}"
        )
    if (
        isinstance(disturbance_Qn, bool)
        or not isinstance(disturbance_Qn, (int, float))
        or not (np.isfinite(disturbance_Qn) and disturbance_Qn > 0)
    ):
        raise InputError(
            f"{where}disturbance_Qn: expected a positive covariance per tick, got "
            f"{disturbance_Qn!r}"
        )


def design(
    model: StateSpaceModel,
    rate_hz: float | None = None,
    Hp: int = 5,
    weights: Mapping[str, Any] | None = None,
    kalman: tuple[Any, Any] | None = None,
    kind: str = "paper",
    disturbance: str = "input",
    disturbance_Qn: float = DEFAULT_DISTURBANCE_QN,
) -> Design:
    """Design the MPC and observer for ``model`` at the loop rate ``rate_hz``.

    Parameters
    ----------
    model : plant (Eq. 1) at any rate; resampled with exact ZOH to ``rate_hz``.
    rate_hz : control-loop rate in Hz (default: the model's own, 1 / Ts).
    Hp : prediction horizon in samples.
    weights : mapping with any of ``Q_diagonal`` / ``R_diagonal`` (Hp per-step diagonals,
        lists of p resp. m values, as in a protocol's controller section) or the authors' ramp
        rule ``Q_diagonal_ramps`` (+ optional ``R_diagonal_ramps``) in the layout of
        ``mpc_design_used_by_authors``. Missing entries are the authors' (the model's own
        ``mpc_design_used_by_authors`` when it has one).
    kalman : (Qn, Rn) noise covariances for L, each a number q (q I), a diagonal or a full
        (m, m) resp. (p, p) matrix; either may be None for the authors' value.
        Per-sample covariances, used unchanged at ``rate_hz``.
    kind : the control law (``control.kinds.KINDS``); for "offset_free" and "constrained" the
        offset-free law is designed too, so that one that cannot be (a disturbance model
        that is not detectable, a singular DC gain) is refused here with the reason.
    disturbance, disturbance_Qn : the offset-free law's disturbance model and its random-walk
        covariance per tick (``control.offset_free.design_offset_free``).

    Returns
    -------
    Design with the gains of ``design_mpc`` and L of ``kalman_predictor_gain``.
    """
    _kind_settings(kind, disturbance, disturbance_Qn, "kind")
    if rate_hz is not None and not (np.isfinite(rate_hz) and rate_hz > 0):
        raise InputError(f"rate_hz: expected a positive loop rate in Hz, got {rate_hz!r}")
    plant = model if rate_hz is None else model.resample(1.0 / float(rate_hz))
    Q, R = _weights(plant, Hp, weights)
    Qn, Rn = kalman if kalman is not None else (None, None)
    Qn = AUTHORS_KALMAN_QN if Qn is None else _covariance("Qn", Qn, plant.m)
    Rn = AUTHORS_KALMAN_RN if Rn is None else _covariance("Rn", Rn, plant.p)
    gains = design_mpc(plant, Hp, Q, R)
    L = kalman_predictor_gain(plant, Qn, Rn)
    result = Design(
        gains=gains,
        L=L,
        Qn=Qn,
        Rn=Rn,
        kind=kind,
        disturbance=disturbance,
        disturbance_Qn=float(disturbance_Qn),
    )
    if kind != "paper":
        result.offset_free()
    log.info(
        "designed %s Hp=%d gains at %.6g Hz for an n=%d model", kind, Hp, 1 / plant.Ts, plant.n
    )
    return result


def read_weights(path: str | Path) -> tuple[dict[str, Any], tuple[Any, Any] | None]:
    """Read a weights file (YAML or JSON) for ``design``: returns (weights, kalman).

    Keys: those of ``design``'s ``weights`` plus optional ``kalman_Qn`` and ``kalman_Rn``
    (cmH2O^2), each a number q (q I), a diagonal or a full matrix, as ``design``'s ``kalman``.
    """
    path = Path(path)
    text = read_text(path, "weights file", "a YAML or JSON mapping of Q_diagonal, R_diagonal, ...")
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: not valid YAML/JSON ({exc})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a mapping with keys {WEIGHT_KEYS + KALMAN_KEYS}")
    weights = {k: v for k, v in data.items() if k not in KALMAN_KEYS}
    if not any(k in data for k in KALMAN_KEYS):
        return weights, None
    return weights, (data.get("kalman_Qn"), data.get("kalman_Rn"))


def gains_to_dict(design: Design) -> dict[str, Any]:
    """The JSON-ready dict of ``design`` in the gains.json layout (module docstring)."""
    g = design.gains
    return {
        "format": GAINS_FORMAT,
        "format_version": GAINS_FORMAT_VERSION,
        "package_version": elps.__version__,
        "rate_hz": design.rate_hz,
        "Hp": g.Hp,
        "model": model_to_dict(design.model),
        "Kca": g.Kca.tolist(),
        "Kcab": g.Kcab.tolist(),
        "K": g.K.tolist(),
        "K1": g.K1.tolist(),
        "L": np.asarray(design.L).tolist(),
        "Q": g.Q.tolist(),
        "R": g.R.tolist(),
        "kalman_Qn": design.Qn.tolist(),
        "kalman_Rn": design.Rn.tolist(),
        "kind": design.kind,
        **(
            {"disturbance": design.disturbance, "disturbance_Qn": design.disturbance_Qn}
            if design.kind != "paper"
            else {}
        ),
    }


def save_gains(design: Design, path: str | Path) -> Path:
    """Write ``design`` as gains.json (module docstring); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(gains_to_dict(design), indent=1))
    return path


def _matrix(data: dict[str, Any], key: str, shape: tuple[int, int], source: str) -> np.ndarray:
    try:
        a = np.asarray(data[key], dtype=float)
    except KeyError:
        raise InputError(f"{source}: missing key {key!r}") from None
    except (TypeError, ValueError):
        raise InputError(f"{source}: {key}: expected a {shape} matrix of numbers") from None
    if a.shape != shape:
        raise InputError(f"{source}: {key}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{source}: {key}: holds NaN or inf")
    return a


def _model_from_dict(data: Any, source: str) -> StateSpaceModel:
    if not isinstance(data, dict) or not all(k in data for k in ("Ts_s", "G", "H", "C")):
        raise InputError(f"{source}: model: expected a model object with Ts_s, G, H, C")
    try:
        return StateSpaceModel(
            G=np.asarray(data["G"], dtype=float),
            H=np.asarray(data["H"], dtype=float),
            C=np.asarray(data["C"], dtype=float),
            D=np.asarray(data["D"], dtype=float) if "D" in data else None,
            Ts=float(data["Ts_s"]),
            K=np.asarray(data["K"], dtype=float) if "K" in data else None,
            meta={k: v for k, v in data.items() if k not in ("G", "H", "C", "D", "K", "Ts_s")},
        )
    except (TypeError, ValueError, InputError) as exc:
        raise InputError(f"{source}: model: {exc}") from None


def load_gains(path: str | Path) -> Design:
    """Read gains.json (``save_gains``) back into a Design, checking it throughout.

    Refused with InputError: not a gains file, a rate that is not 1 / model Ts, a horizon that
    is not a positive integer, any matrix of the wrong shape for (n, m, p, Hp) or holding
    NaN/inf, Kca/Kcab that do not follow from the model (Eqs. 5-6), K1 not the first m rows
    of K, a kind or disturbance setting that is not one, an offset-free law that cannot be
    designed on the file's gains.
    """
    path = Path(path)
    source = str(path)
    data = read_json(path, "gains file")
    if not isinstance(data, dict) or data.get("format") != GAINS_FORMAT:
        raise InputError(f'{source}: not a gains file (expected "format": "{GAINS_FORMAT}")')
    if data.get("format_version") != GAINS_FORMAT_VERSION:
        raise InputError(
            f"{source}: format_version {data.get('format_version')!r}; this version of elps "
            f"reads {GAINS_FORMAT_VERSION}"
        )
    model = _model_from_dict(data.get("model"), source)
    Hp = data.get("Hp")
    if isinstance(Hp, bool) or not isinstance(Hp, int) or Hp < 1:
        raise InputError(f"{source}: Hp: expected a positive integer horizon, got {Hp!r}")
    rate_hz = data.get("rate_hz")
    if (
        isinstance(rate_hz, bool)
        or not isinstance(rate_hz, (int, float))
        or not abs(rate_hz * model.Ts - 1.0) < 1e-9
    ):
        raise InputError(
            f"{source}: rate_hz = {rate_hz!r} does not match the model's sample time "
            f"Ts_s = {model.Ts!r} (expected rate_hz = 1 / Ts_s = {1 / model.Ts:.9g})"
        )
    n, m, p = model.n, model.m, model.p
    shapes = {
        "Kca": (Hp * p, n),
        "Kcab": (Hp * p, Hp * m),
        "K": (Hp * m, Hp * p),
        "K1": (m, Hp * p),
        "L": (n, p),
        "Q": (Hp * p, Hp * p),
        "R": (Hp * m, Hp * m),
        "kalman_Qn": (m, m),
        "kalman_Rn": (p, p),
    }
    mats = {key: _matrix(data, key, shape, source) for key, shape in shapes.items()}
    Kca, Kcab = prediction_matrices(model, Hp)
    for key, expected in (("Kca", Kca), ("Kcab", Kcab)):
        if not np.allclose(mats[key], expected, rtol=1e-9, atol=1e-12 * np.abs(expected).max()):
            raise InputError(f"{source}: {key} does not follow from the model (Eqs. 5-6)")
    if not np.array_equal(mats["K1"], mats["K"][:m]):
        raise InputError(f"{source}: K1 is not the first m = {m} rows of K")
    gains = MPCGains(
        Kca=mats["Kca"],
        Kcab=mats["Kcab"],
        K=mats["K"],
        K1=mats["K1"],
        Hp=Hp,
        Q=mats["Q"],
        R=mats["R"],
        model=model,
    )
    kind = data.get("kind", "paper")
    disturbance = data.get("disturbance", "input")
    disturbance_Qn = data.get("disturbance_Qn", DEFAULT_DISTURBANCE_QN)
    _kind_settings(kind, disturbance, disturbance_Qn, f"{source}: kind")
    loaded = Design(
        gains=gains,
        L=mats["L"],
        Qn=mats["kalman_Qn"],
        Rn=mats["kalman_Rn"],
        kind=kind,
        disturbance=disturbance,
        disturbance_Qn=float(disturbance_Qn),
    )
    if kind != "paper":
        try:
            loaded.offset_free()
        except InputError as exc:
            raise InputError(f"{source}: kind {kind}: {exc}") from None
    return loaded


def write_gains_header(design: Design, path: str | Path, source: str = "") -> Path:
    """The firmware's C header of ``design`` (``control.c_header``); returns the path.

    ``source`` (e.g. the model file) is named in the header's comment.
    """
    comment = (
        f"ELPS controller gains (elps-design, elps {elps.__version__})\n"
        f"model: {source or 'in memory'}, n = {design.model.n}, loop rate "
        f"{design.rate_hz:.6g} Hz, Hp = {design.Hp}\n"
        "G, H, C: Eq. 1; L: Eq. 8; Kca: Eq. 5; K1: first m rows of Eq. 7"
    )
    return write_header(path, design.firmware(), comment)


def write_offset_free_c(
    design: Design, folder: str | Path, source: str = "", u_limit_V: float = 10.0
) -> tuple[Path, Path]:
    """The offset-free law of ``design`` for a firmware: ``elps_offset_free.h`` (its gains) and
    ``elps_offset_free.c`` (one tick) in ``folder`` (``control.offset_free_c``), the drives
    clamped to +-``u_limit_V``; returns their paths. ``source`` as for
    ``write_gains_header``."""
    comment = (
        f"ELPS offset-free MPC (elps-design, elps {elps.__version__})\n"
        f"model: {source or 'in memory'}, n = {design.model.n}, loop rate "
        f"{design.rate_hz:.6g} Hz, Hp = {design.Hp}, {design.disturbance} disturbance, "
        f"Qd = {design.disturbance_Qn:g}\n"
        f"y: p1, p2 averaged over the last {DEFAULT_FILTER_SAMPLES} ticks, as the observer "
        "models them"
    )
    return write_c_reference(design.offset_free(), folder, u_limit_V, comment)


@dataclass(frozen=True)
class Preview:
    """A simulated closed-loop run of a design: its run directory and tracking errors.

    rms_dP_cmH2O, rms_Pavg_cmH2O : RMS of the true (simulated) dP and Pavg minus their
    references, after the first ``PREVIEW_SETTLE_S`` s.
    """

    run_dir: Path
    rms_dP_cmH2O: float
    rms_Pavg_cmH2O: float


def preview_protocol(
    protocol: str | Path, design: Design, gains_file: str = "gains.json"
) -> Protocol:
    """The protocol a preview of ``design`` runs: ``protocol`` (a YAML file or the name of a
    shipped one, ``fig4_triad``) at the design's loop rate and horizon, without the camera,
    its controller the design's kind (and disturbance model) running ``gains_file`` (a path
    relative to the preview's protocol file).

    Checked as every protocol is (``ProtocolError`` for one that cannot run at that rate), so
    that ``elps-design`` can refuse before it writes anything. Returns the
    ``elps.acquisition.protocol.Protocol``; its ``source_text`` is the preview's YAML.
    """
    path = protocol_path(protocol)
    config = resolved_config(load_protocol(path))
    config["loop_rate_hz"] = design.rate_hz
    config["controller"]["Hp"] = design.Hp
    config["controller"]["gains"] = gains_file
    config["controller"]["kind"] = design.kind
    if design.kind != "paper":
        config["controller"]["disturbance"] = design.disturbance
        config["controller"]["disturbance_Qn"] = design.disturbance_Qn
    config["camera"]["enabled"] = False
    return parse_protocol(
        yaml.safe_dump(config, sort_keys=False),
        source=f"{path} (at the design's {design.rate_hz:g} Hz, Hp = {design.Hp}, {design.kind})",
        base_dir=path.parent,
    )


def preview(
    gains_path: str | Path,
    protocol: str | Path,
    run_dir: str | Path,
    seed: int | None = None,
    progress: bool = False,
) -> Preview:
    """Run the gains of ``gains_path`` on ``protocol`` in the simulator (no camera).

    ``protocol`` is a protocol YAML or the name of a shipped one (``fig4_triad``). The run goes
    through ``elps.acquisition.session.acquire`` with the protocol of ``preview_protocol``,
    written beside ``run_dir`` as ``<run_dir name>_protocol.yaml``, naming ``gains_path``
    relative to itself (the pair can move together); ``run_dir`` is written. ``progress``
    shows the run's progress bar. A run that does not complete is an InputError (Ctrl-C:
    KeyboardInterrupt).
    """
    # imported here: session imports this module to run gains.json
    from elps.acquisition.session import acquire

    gains_path = Path(gains_path).resolve()
    run_dir = Path(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    variant = run_dir.parent / f"{run_dir.name}_protocol.yaml"
    gains_file = os.path.relpath(gains_path, variant.parent.resolve())
    variant.write_text(preview_protocol(protocol, load_gains(gains_path), gains_file).source_text)
    outcome = acquire(variant, run_dir, seed=seed, backend="sim", progress=progress).outcome
    advice = "try another --protocol, or --no-preview"
    outcome.require_completed(f"preview on {protocol}: the run", advice)
    ds = elps.open_run(run_dir)
    settled = ds.time.values >= PREVIEW_SETTLE_S
    rms = [
        float(np.sqrt(np.mean((ds[f"true_{y}"] - ds[f"{y}_ref"]).values[settled] ** 2)))
        for y in ("dP", "Pavg")
    ]
    return Preview(run_dir=run_dir, rms_dP_cmH2O=rms[0], rms_Pavg_cmH2O=rms[1])


def relocate_preview(run_dir: str | Path, old_folder: str | Path, new_folder: str | Path) -> None:
    """Point the files a preview run recorded (its metadata's ``protocol_file`` and
    ``gains.file``) from under ``old_folder`` to under ``new_folder``: for a design written
    in ``old_folder`` and then moved to ``new_folder`` as a whole (``elps-design`` writes a
    staging folder and moves it into place once complete)."""
    path = Path(run_dir) / "metadata.json"
    meta = read_json(path, "run metadata")
    old, new = Path(old_folder).resolve(), Path(new_folder).resolve()

    def moved(recorded: str | None) -> str | None:
        if recorded is None or not Path(recorded).is_relative_to(old):
            return recorded
        return str(new / Path(recorded).relative_to(old))

    meta["protocol_file"] = moved(meta.get("protocol_file"))
    meta["gains"]["file"] = moved(meta["gains"].get("file"))
    write_json_atomic(path, meta)


def preview_figure(result: Preview, path: str | Path, title: str = "") -> Path:
    """Plot a preview run: dP and Pavg (true and measured) over their references, and u1, u2.

    Written with matplotlib's Agg canvas (PNG, or any format the suffix names).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ds = elps.open_run(result.run_dir)
    t = ds.time.values
    fig = Figure(figsize=(9, 7), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, 1, sharex=True)
    for ax, y, rms in zip(
        axes[:2], ("dP", "Pavg"), (result.rms_dP_cmH2O, result.rms_Pavg_cmH2O), strict=True
    ):
        ax.plot(t, ds[f"{y}_ref"].values, "k--", lw=1, label="reference")
        ax.plot(t, ds[y].values, color="0.6", lw=0.6, label="measured (filtered)")
        ax.plot(t, ds[f"true_{y}"].values, color="C0", lw=1, label=f"true, RMS error {rms:.3f}")
        ax.set_ylabel(f"{y} (cmH2O)")
        ax.legend(loc="upper right", fontsize=8)
    axes[2].plot(t, ds.u1.values, lw=0.8, label="u1")
    axes[2].plot(t, ds.u2.values, lw=0.8, label="u2")
    axes[2].set_ylabel("drive (V)")
    axes[2].set_xlabel("time (s)")
    axes[2].legend(loc="upper right", fontsize=8)
    fig.suptitle(title or f"closed-loop preview: {Path(result.run_dir).name}")
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path


__all__ = [
    "Design",
    "Preview",
    "design",
    "gains_to_dict",
    "load_gains",
    "preview",
    "preview_figure",
    "preview_protocol",
    "read_weights",
    "relocate_preview",
    "save_gains",
    "write_gains_header",
    "write_offset_free_c",
]
