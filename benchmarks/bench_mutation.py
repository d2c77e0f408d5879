"""Mutation score of processing, metrics and reports, measured on a random sample of mutants.

    nice -n 10 python benchmarks/bench_mutation.py all [--per-module 12] [--seed 15]
        [--workdir /tmp/elps-mutation]

The modules and the tests run for each are in ``benchmarks/mutation.toml``. The steps:

``prepare``
    Copies the checkout to ``--workdir`` (cosmic-ray mutates files in place), makes ``elps``
    import the copy's files (a ``sitecustomize.py`` that points the editable install's finder
    at the copy), runs ``cosmic-ray init`` and the operator filter, then draws ``--per-module``
    mutants of every module (a fixed seed, per module, from the mutants sorted by position:
    the same source and seed give the same sample) and marks the others skipped.
``exec``
    ``cosmic-ray exec`` over the sample (resumable: run it again after a Ctrl-C). The test
    command is this script's ``run-tests``: it finds the mutated module by its hash and runs
    only that module's tests (``pytest -x``, no slow tests).
``report``
    Killed share per module, per stage and overall, with a 95 % Clopper-Pearson interval, and
    every survivor with its diff (also written to ``WORKDIR/.mutation/report.md``).

The whole set is 14 208 mutants (2026-12-16) at ~10-60 s each (pytest start-up plus the
tests), far too many for one machine, hence the sample: the score it gives is an estimate,
and says so. docs/reliability.md ("Mutation testing") has the measured sample.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import random
import shutil
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10; cosmic-ray depends on tomli there
    import tomli as tomllib


REPO = Path(__file__).resolve().parents[1]
CONFIG = Path("benchmarks/mutation.toml")
STATE = Path(".mutation")
SESSION = STATE / "session.sqlite"
NOT_IN_SAMPLE = "not in the sample"
NO_MUTATED_MODULE = "bench_mutation: no mutated module found"

SITECUSTOMIZE = '''"""Point the editable elps install at this copy (from bench_mutation.py)."""

import sys

for _name, _module in list(sys.modules.items()):
    if _name.startswith("__editable__") and "elps" in _name and hasattr(_module, "MAPPING"):
        for _key, _path in list(_module.MAPPING.items()):
            if _path.startswith({origin!r}):
                _module.MAPPING[_key] = {copy!r} + _path[len({origin!r}):]
'''


def load_config(root: Path) -> dict:
    with open(root / CONFIG, "rb") as f:
        return tomllib.load(f)


def module_tests(root: Path) -> dict[str, list[str]]:
    """Module path (relative to the checkout) -> the test files run for its mutants."""
    return load_config(root)["elps-mutation"]["tests"]


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def child_env(workdir: Path) -> dict[str, str]:
    env = dict(os.environ)
    site = str(workdir / STATE / "site")
    env["PYTHONPATH"] = site + os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else site
    return env


def prepare(workdir: Path, per_module: int, seed: int, force: bool) -> None:
    if workdir.exists():
        if not force:
            sys.exit(f"--workdir {workdir} exists (use --force to replace it)")
        shutil.rmtree(workdir)
    ignore = shutil.ignore_patterns(
        ".git", "build", "__pycache__", "*.egg-info", ".pytest_cache", ".ruff_cache"
    )
    shutil.copytree(REPO, workdir, ignore=ignore)
    site = workdir / STATE / "site"
    site.mkdir(parents=True)
    (site / "sitecustomize.py").write_text(
        SITECUSTOMIZE.format(origin=str(REPO), copy=str(workdir))
    )
    imported = subprocess.run(
        [sys.executable, "-c", "import elps.processing.flow as f; print(f.__file__)"],
        cwd=workdir,
        env=child_env(workdir),
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    if not Path(imported).is_relative_to(workdir):
        sys.exit(f"elps imports {imported}, not the copy: is elps installed editable from {REPO}?")
    print(f"copy at {workdir}; elps imports {imported}")

    tests = module_tests(workdir)
    manifest = {module: sha256(workdir / module) for module in tests}
    (workdir / STATE / "manifest.json").write_text(json.dumps(manifest, indent=1))
    cosmic_ray(workdir, "cosmic-ray", "init", str(CONFIG), str(SESSION))
    cosmic_ray(workdir, "cr-filter-operators", str(SESSION), str(CONFIG))
    sample = draw_sample(workdir, per_module, seed)
    (workdir / STATE / "sample.json").write_text(json.dumps(sample, indent=1))
    n = sum(len(s["job_ids"]) for s in sample["modules"].values())
    total = sum(s["mutants"] for s in sample["modules"].values())
    print(f"sample: {n} of {total} mutants (seed {seed}, {per_module} per module)")


def cosmic_ray(workdir: Path, *command: str) -> None:
    subprocess.run(command, cwd=workdir, env=child_env(workdir), check=True)


def draw_sample(workdir: Path, per_module: int, seed: int) -> dict:
    """Draw ``per_module`` mutants of each module; mark the rest skipped."""
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    with use_db(str(workdir / SESSION), WorkDB.Mode.open) as db:
        by_module: dict[str, list] = defaultdict(list)
        for item in db.pending_work_items:  # after the operator filter
            (mutation,) = item.mutations
            by_module[str(mutation.module_path)].append((mutation, item.job_id))
        sample: dict = {"seed": seed, "per_module": per_module, "modules": {}}
        skipped = []
        for module in sorted(by_module):
            items = sorted(
                by_module[module],
                key=lambda m: (m[0].start_pos, m[0].end_pos, m[0].operator_name, m[0].occurrence),
            )
            # A seed per module: adding a module does not change the others' samples.
            rng = random.Random(f"{seed}/{module}")
            chosen = set(rng.sample(range(len(items)), min(per_module, len(items))))
            sample["modules"][module] = {
                "mutants": len(items),
                "job_ids": [items[i][1] for i in sorted(chosen)],
            }
            skipped += [job for i, (_, job) in enumerate(items) if i not in chosen]
        db.set_multiple_results(
            skipped, WorkResult(worker_outcome=WorkerOutcome.SKIPPED, output=NOT_IN_SAMPLE)
        )
    return sample


def execute(workdir: Path) -> None:
    start = time.monotonic()
    before = len(results(workdir))
    try:
        cosmic_ray(workdir, "cosmic-ray", "exec", str(CONFIG), str(SESSION))
    except (KeyboardInterrupt, subprocess.CalledProcessError):
        # cosmic-ray puts the mutated file back on Ctrl-C; the results so far are kept
        print("exec stopped: `exec` again resumes, `report` gives the mutants run so far")
    done = len(results(workdir)) - before
    seconds = time.monotonic() - start
    timing = workdir / STATE / "timing.json"
    runs = json.loads(timing.read_text()) if timing.exists() else []
    runs.append({"mutants": done, "seconds": round(seconds, 1)})
    timing.write_text(json.dumps(runs, indent=1))
    if done:
        print(f"{done} mutants in {seconds:.0f} s ({seconds / done:.1f} s a mutant)")


def results(workdir: Path) -> dict[str, tuple]:
    """job id -> (mutation spec, result) for the sampled mutants that have run."""
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import WorkerOutcome

    sample = json.loads((workdir / STATE / "sample.json").read_text())
    sampled = {job for s in sample["modules"].values() for job in s["job_ids"]}
    with use_db(str(workdir / SESSION), WorkDB.Mode.open) as db:
        return {
            item.job_id: (item.mutations[0], result)
            for item, result in db.completed_work_items
            if item.job_id in sampled and result.worker_outcome != WorkerOutcome.SKIPPED
        }


def killed_share(killed: int, n: int) -> str:
    from scipy.stats import binomtest

    if n == 0:
        return "no mutants run"
    ci = binomtest(killed, n).proportion_ci(confidence_level=0.95)
    return f"{killed}/{n} killed = {killed / n:.0%} (95 % CI {ci.low:.0%}-{ci.high:.0%})"


def weighted_share(rows: dict[str, tuple[int, int, int]]) -> str:
    """The share over all mutants, each module weighted by its number of mutants.

    rows: module -> (killed, run, mutants of the module). A stratified estimate with a normal
    approximation of its 95 % interval (modules with no mutant run are left out).
    """
    strata = [(k, n, size) for k, n, size in rows.values() if n]
    total = sum(size for _, _, size in strata)
    share = sum(size / total * k / n for k, n, size in strata)
    variance = sum((size / total) ** 2 * (k / n) * (1 - k / n) / n for k, n, size in strata)
    half = 1.96 * math.sqrt(variance)
    return f"{share:.0%} (± {half:.0%}, over {total} mutants)"


def report(workdir: Path) -> str:
    from cosmic_ray.work_item import TestOutcome

    sample = json.loads((workdir / STATE / "sample.json").read_text())
    done = results(workdir)
    rows: dict[str, tuple[int, int, int]] = {}
    survivors = []
    for module, s in sample["modules"].items():
        run = [done[job] for job in s["job_ids"] if job in done]
        killed = [r for _, r in run if r.test_outcome != TestOutcome.SURVIVED]
        rows[module] = (len(killed), len(run), s["mutants"])
        survivors += [
            (job, *done[job])
            for job in s["job_ids"]
            if job in done and done[job][1].test_outcome == TestOutcome.SURVIVED
        ]
    lines = [
        f"Sample: seed {sample['seed']}, {sample['per_module']} mutants per module, "
        f"{sum(n for _, n, _ in rows.values())} run of "
        f"{sum(len(s['job_ids']) for s in sample['modules'].values())} drawn "
        f"(of {sum(size for _, _, size in rows.values())} after the operator filter)",
        "",
    ]
    for module, (k, n, size) in rows.items():
        lines.append(f"{module:28s} {killed_share(k, n)}   [{size} mutants]")
    lines.append("")
    for stage in sorted({m.split("/")[0] for m in rows}):
        stage_rows = {m: r for m, r in rows.items() if m.startswith(stage + "/")}
        k = sum(r[0] for r in stage_rows.values())
        n = sum(r[1] for r in stage_rows.values())
        lines.append(f"{stage:28s} {killed_share(k, n)}; weighted {weighted_share(stage_rows)}")
    k = sum(r[0] for r in rows.values())
    n = sum(r[1] for r in rows.values())
    lines.append(f"{'overall':28s} {killed_share(k, n)}; weighted {weighted_share(rows)}")
    suspicious = [job for job, (_, r) in done.items() if NO_MUTATED_MODULE in (r.output or "")]
    if suspicious:
        lines.append(f"WARNING: {len(suspicious)} mutants ran no test: {suspicious}")
    timing = workdir / STATE / "timing.json"
    if timing.exists():
        runs = json.loads(timing.read_text())
        mutants = sum(r["mutants"] for r in runs)
        if mutants:
            seconds = sum(r["seconds"] for r in runs)
            each = seconds / mutants
            lines.append(f"time: {seconds:.0f} s for {mutants} mutants ({each:.1f} s each)")
    lines += ["", f"Survivors ({len(survivors)}):", ""]
    survivors.sort(key=lambda s: (str(s[1].module_path), s[1].start_pos))
    for job, mutation, result in survivors:
        lines.append(
            f"- {job} {mutation.module_path}:{mutation.start_pos[0]} {mutation.operator_name} "
            f"occurrence {mutation.occurrence}"
        )
        lines += ["    " + line for line in (result.diff or "").splitlines()]
    text = "\n".join(lines)
    (workdir / STATE / "report.md").write_text(text + "\n")
    return text


def run_tests() -> None:
    """The test command of a mutant (run by cosmic-ray in the copy): its module's tests."""
    root = Path.cwd()
    manifest = json.loads((root / STATE / "manifest.json").read_text())
    mutated = [m for m, digest in manifest.items() if sha256(root / m) != digest]
    if not mutated:
        sys.exit(NO_MUTATED_MODULE)
    tests = module_tests(root)
    selected = list(dict.fromkeys(test for module in mutated for test in tests[module]))
    command = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *selected]
    os.execv(sys.executable, command)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("step", choices=["all", "prepare", "exec", "report", "run-tests"])
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/elps-mutation"))
    parser.add_argument("--per-module", type=int, default=12, help="mutants drawn per module")
    parser.add_argument("--seed", type=int, default=15)
    parser.add_argument("--force", action="store_true", help="replace an existing --workdir")
    args = parser.parse_args()
    if args.step == "run-tests":
        run_tests()
    workdir = args.workdir.resolve()
    if args.step in ("all", "prepare"):
        prepare(workdir, args.per_module, args.seed, args.force)
    if args.step in ("all", "exec"):
        execute(workdir)
    if args.step in ("all", "report"):
        print(report(workdir))


if __name__ == "__main__":
    main()
