"""Benchmark of system identification (elps.acquisition.identification.estimator).

1. Time to identify the rig's n = 6 model from 15 s of 300 Hz data (4500 samples, 2 inputs,
   2 outputs; the authors' model excited by the paper's RBS, ±0.6 V, 30 Hz band, plus
   0.02 cmH2O sensor noise): subspace step, refinement, total; with the BLAS thread setting
   as found and with OPENBLAS_NUM_THREADS=1 (a subprocess).
2. DaISy records (../shared/data/sysid_daisy, or $ELPS_SHARED_DATA/sysid_daisy): free-
   simulation validation fit per output of the subspace estimate and of the refinement with
   focus "prediction" (the default) and "simulation".
3. Peers, when a throwaway venv /tmp/cmpvenv has nfoursid and/or sippy-unipi installed
   (python -m venv /tmp/cmpvenv && /tmp/cmpvenv/bin/pip install nfoursid sippy-unipi): their
   N4SID estimates on the same records, scored by the same ``compare``.

Run: /work/venv/bin/python benchmarks/bench_identify.py [--timing-only]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from elps.acquisition.control.model import StateSpaceModel, load_model, reference_model_path
from elps.acquisition.identification.estimator import compare, identify
from elps.acquisition.identification.excitation import random_binary

PEER_PYTHON = Path("/tmp/cmpvenv/bin/python")

DAISY = [
    # name, inputs, estimation samples, Ts (s), orders, the order chosen (compared with peers)
    ("CD_player_arm.dat", 2, 1200, 1.0, (4, 6, 8), 6),
    ("dryer.dat", 1, 500, 0.08, (4,), 4),
    ("robot_arm.dat", 1, 600, 1.0, (4, 6), 6),
]

PEER_SCRIPT = r"""
import json, sys, warnings
import numpy as np
warnings.simplefilter("ignore")
data = np.load(sys.argv[1])
u, y, n = data["u"], data["y"], int(data["n"])
out = {}
try:
    import pandas as pd
    from nfoursid.nfoursid import NFourSID
    cols_u = [f"u{j}" for j in range(u.shape[1])]
    cols_y = [f"y{j}" for j in range(y.shape[1])]
    frame = pd.DataFrame(np.hstack([u, y]), columns=cols_u + cols_y)
    est = NFourSID(frame, output_columns=cols_y, input_columns=cols_u, num_block_rows=10)
    est.subspace_identification()
    ss, _ = est.system_identification(rank=n)
    out["nfoursid"] = {k: np.asarray(getattr(ss, k)).tolist() for k in ("a", "b", "c", "d")}
except Exception as exc:
    out["nfoursid"] = {"error": repr(exc)[:200]}
try:
    from sippy_unipi import system_identification
    sys_id = system_identification(y.T, u.T, "N4SID", SS_fixed_order=n)
    out["sippy N4SID"] = {k: np.asarray(getattr(sys_id, K)).tolist()
                          for k, K in (("a", "A"), ("b", "B"), ("c", "C"), ("d", "D"))}
except Exception as exc:
    out["sippy N4SID"] = {"error": repr(exc)[:200]}
print(json.dumps(out))
"""


def shared_data() -> Path:
    env = os.environ.get("ELPS_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def rig_records(seed: int = 7):
    true = load_model(reference_model_path())
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(2):
        u = random_binary(4500, 0.6, 30.0, true.Ts, rng, n_inputs=2)
        out.append((u, true.simulate(u)[0] + 0.02 * rng.standard_normal((4500, 2))))
    return true, out


def rig_timing(repeats: int = 3) -> None:
    true, ((u, y), (u_val, y_val)) = rig_records()
    rows = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sub = identify(u, y, true.Ts, 6, refine=False)
        t1 = time.perf_counter()
        ref = identify(u, y, true.Ts, 6)
        t2 = time.perf_counter()
        rows.append((t1 - t0, t2 - t1))
    sub_s = min(r[0] for r in rows)
    total_s = min(r[1] for r in rows)
    info = ref.meta["identification"]
    threads = os.environ.get("OPENBLAS_NUM_THREADS", "default")
    load = os.getloadavg()[0]
    print(
        f"\nrig, 4500 samples, n = 6, BLAS threads {threads}, load average {load:.1f}"
        f" (best of {repeats})"
    )
    print(f"  subspace step     {sub_s:6.2f} s")
    print(
        f"  refinement        {total_s - sub_s:6.2f} s   ({info['refinement']}, "
        f"PEM cost {info['subspace_cost']:.4f} -> {info['refined_cost']:.4f})"
    )
    print(f"  total (identify)  {total_s:6.2f} s")
    for name, model in (("subspace", sub), ("refined", ref)):
        fit = compare(model, u_val, y_val).fit_simulation_percent
        print(f"  validation fit, {name:8s} {np.round(fit, 2).tolist()} %")


def daisy_record(name: str, n_inputs: int, n_estimate: int):
    d = np.loadtxt(shared_data() / "sysid_daisy" / name)
    u, y = d[:, :n_inputs], d[:, n_inputs:]
    mu, my = u[:n_estimate].mean(axis=0), y[:n_estimate].mean(axis=0)
    u, y = u - mu, y - my
    return u[:n_estimate], y[:n_estimate], u[n_estimate:], y[n_estimate:]


def daisy_table() -> None:
    if not (shared_data() / "sysid_daisy").is_dir():
        print(f"\nDaISy: {shared_data() / 'sysid_daisy'} not present, skipped")
        return
    print(
        "\nDaISy, free-simulation validation fit % per output (means of the estimation part"
        " removed)"
    )
    print(
        f"  {'record':18s} {'n':>2s}  {'subspace':16s} {'PEM prediction':16s} "
        f"{'PEM simulation':16s} {'time s':>6s}"
    )
    for name, n_inputs, n_estimate, Ts, orders, _ in DAISY:
        u, y, u_val, y_val = daisy_record(name, n_inputs, n_estimate)
        for n in orders:
            cells = []
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                for kwargs in ({"refine": False}, {}, {"focus": "simulation"}):
                    model = identify(u, y, Ts, n, **kwargs)
                    cells.append(compare(model, u_val, y_val).fit_simulation_percent)
            elapsed = time.perf_counter() - t0
            text = [" ".join(f"{v:5.1f}" for v in c).ljust(16) for c in cells]
            print(f"  {name:18s} {n:2d}  {text[0]} {text[1]} {text[2]} {elapsed:6.1f}")


def peers() -> None:
    if not PEER_PYTHON.is_file():
        print(f"\npeers: {PEER_PYTHON} absent, skipped")
        return
    cases = []
    true, ((u, y), (u_val, y_val)) = rig_records()
    cases.append(("rig (4500)", u, y, u_val, y_val, true.Ts, 6))
    if (shared_data() / "sysid_daisy").is_dir():
        for name, n_inputs, n_estimate, Ts, _, chosen in DAISY:
            cases.append((name, *daisy_record(name, n_inputs, n_estimate), Ts, chosen))
    print("\npeers (N4SID), free-simulation validation fit % per output, same compare()")
    with tempfile.TemporaryDirectory() as tmp:
        for label, u, y, u_val, y_val, Ts, n in cases:
            path = Path(tmp) / "data.npz"
            np.savez(path, u=u, y=y, n=n)
            t0 = time.perf_counter()
            run = subprocess.run(
                [str(PEER_PYTHON), "-c", PEER_SCRIPT, str(path)],
                capture_output=True,
                text=True,
                timeout=600,
            )
            elapsed = time.perf_counter() - t0
            if run.returncode != 0:
                print(f"  {label}: peer script failed: {run.stderr.strip()[-200:]}")
                continue
            for peer, mats in json.loads(run.stdout).items():
                if "error" in mats:
                    print(f"  {label:18s} n={n:2d} {peer:12s} error {mats['error']}")
                    continue
                model = StateSpaceModel(mats["a"], mats["b"], mats["c"], mats["d"], Ts)
                try:
                    fit = np.round(compare(model, u_val, y_val).fit_simulation_percent, 1)
                    text = str(fit.tolist())
                except Exception as exc:  # an unstable peer estimate
                    text = f"not comparable: {exc}"
                print(f"  {label:18s} n={n:2d} {peer:12s} {text}  ({elapsed:.1f} s both peers)")


def main() -> None:
    rig_timing()
    if "--timing-only" in sys.argv:
        return
    if "OPENBLAS_NUM_THREADS" not in os.environ:
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        subprocess.run([sys.executable, __file__, "--timing-only"], env=env, check=True)
    daisy_table()
    peers()


if __name__ == "__main__":
    main()
