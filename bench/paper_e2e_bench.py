"""End to end against the paper's code: `python bench/paper_e2e_bench.py --paper PATH --paper-deps PATH
[--scenarios 2000] [--rounds 2] [--threads 2 1]`.

From the scenario files to forecasts in memory or in the database, each side in fresh processes on the
same files, timed as a user runs them (interpreter start and imports included):

- the paper (jchengai/forecast-mae, imported from PATH at run time, never copied into this repository;
  its model dependencies timm and natten from ``--paper-deps``, set up as ``bench/paper_code.py`` does for
  ``bench/paper_bench.py``): one process runs its ``Av2Extractor`` over every scenario (with T threads,
  in T forked worker processes, as its ``preprocess.py --parallel`` spreads the extraction over Ray
  workers; the samples come back to the main process), then its own ``ModelForecast`` in eval mode
  forecasts them in batches of 32 collated by its ``collate_fn``, under ``torch.inference_mode``, T torch
  threads. The forecasts (``y_hat``, ``pi``) stay in memory: the paper's code writes none.
- fmae: ``fmae ingest av2 DIR --db NEW.duckdb --workers T`` and ``fmae predict --checkpoint CKPT`` (batch 32),
  two CLI processes into a new database file each round: the README's shortest path (predict computes the
  features it needs). ``--features-build`` runs ``fmae features build`` between the two as well (the path of
  a user who caches the features first, for training or for several predicts).

Both use the same weights: a random, seeded fmae forecasting checkpoint at the paper's default sizes
(``torch.manual_seed(0)``, as paper_bench builds its models), which ``fmae predict`` reads and the
paper's ``ModelForecast`` loads strictly (``load_state_dict(strict=True)``; the parameter layout is the
paper's). At 1 thread both sides are also pinned to one CPU (``sched_setaffinity``, inherited by their
child processes) with ``OMP_NUM_THREADS=1``; at 2 threads nothing is pinned (the user's case on this
2-core machine).

Before timing, both sides run on a sample of the scenarios (``--check-scenarios``, every k-th file,
copied into a folder of their own) and their forecasts are compared in the paper's frame (each
scenario's local frame: fmae's stored world-frame predictions rotated back with its float64 origin and
heading): positions to 1e-4 m, mode probabilities to 1e-5; the bench stops without timing if they
differ. The same comparison is repeated on the timed rounds' own outputs (the paper's process keeps
the sample's forecasts, fmae's are read from the round's database), with the number of scenarios each
side forecast.

The rounds are interleaved (paper, fmae, paper, fmae, ...) so that a change of the shared machine's
load falls on both. Per round: wall seconds, CPU seconds (user + system of the processes and of the
children they waited for: the paper's extraction workers, fmae's ingest readers), the 1-minute load
average before and after, and each side's phases. The summary gives the median wall and CPU per side,
their ratios, and the rates per scenario. Without ``--paper`` (or when the paper's modules do not import)
the bench says so and exits 0.

Scenarios: half copies of the real AV2 scenario under new ids (``FMAE_SHARED_DATA``, when present), half
synthetic ones (seed 2024), as ``bench/paper_preprocess_bench.py`` makes them; ``--work DIR`` keeps them.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bench"))

RUN = "paper-e2e"
BATCH = 32
TOLERANCE_M = 1e-4  # forecast positions, paper frame
TOLERANCE_P = 1e-5  # mode probabilities
SKIP_EXIT = 3  # the paper child's exit status when the paper's code does not import


# ---- the paper's side (a child process: `paper_e2e_bench.py _paper-child JSON`; imports nothing of fmae) ----

_EXTRACTOR: Any = None


def _worker_init() -> None:
    import torch  # lazy: the child's own import, already loaded in the forked parent

    torch.set_num_threads(1)


def _extract(path: str) -> bytes:
    """One scenario's sample, extracted by the paper's extractor, pickled for the trip back (plain
    pickle: the storage travels in the bytes, no shared-memory file descriptor per tensor)."""
    return pickle.dumps(_EXTRACTOR.get_data(Path(path)), protocol=pickle.HIGHEST_PROTOCOL)


def paper_child(spec: dict[str, Any]) -> None:
    """Runs the paper's extractor over ``spec["files"]`` and its ModelForecast over the samples; prints one
    JSON line (phases, counts); saves the forecasts of ``spec["keep"]`` scenarios to ``spec["out"]``."""
    global _EXTRACTOR
    start = time.perf_counter()
    sys.path.insert(0, spec["paper"])
    import multiprocessing  # lazy: only the child uses it

    import torch  # lazy: the child's own imports, timed as the paper's start-up
    from paper_code import PaperUnavailable, load_paper  # lazy: imports torch only

    threads = int(spec["threads"])
    torch.set_num_threads(threads)
    try:
        from src.datamodule.av2_extractor import Av2Extractor  # lazy: the paper's code, from --paper
    except Exception as exc:
        print(f"the paper's extractor does not import from {spec['paper']}: {type(exc).__name__}: {exc}", file=sys.stderr)
        raise SystemExit(SKIP_EXIT) from exc
    files = Path(spec["files"]).read_text().split()
    _EXTRACTOR = Av2Extractor(mode="val")
    imported = time.perf_counter()
    cpu0 = time.process_time()
    if threads > 1:
        # forked before the model exists (no torch thread pool yet in this process)
        pool = multiprocessing.get_context("fork").Pool(threads, initializer=_worker_init)
        chunk = max(1, min(50, len(files) // (threads * 4)))
        samples = [pickle.loads(b) for b in pool.imap(_extract, files, chunksize=chunk)]
        pool.close()
        pool.join()
    else:
        samples = [_EXTRACTOR.get_data(Path(f)) for f in files]
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    extract_cpu = time.process_time() - cpu0 + kids.ru_utime + kids.ru_stime
    extracted = time.perf_counter()
    try:
        classes, collate_fn, notes = load_paper(Path(spec["paper"]), Path(spec["deps"]) if spec["deps"] else None)
    except PaperUnavailable as exc:
        print(str(exc), file=sys.stderr)
        raise SystemExit(SKIP_EXIT) from exc
    model = classes["forecast"]()
    state = torch.load(spec["checkpoint"], map_location="cpu", weights_only=True)["state_dict"]
    model.load_state_dict(state, strict=True)
    model.eval()
    loaded = time.perf_counter()
    cpu1 = time.process_time()
    y_hat, pi = [], []
    with torch.inference_mode():
        for b in range(0, len(samples), BATCH):
            out = model(collate_fn(samples[b : b + BATCH]))
            y_hat.append(out["y_hat"])
            pi.append(out["pi"])
    forecast_cpu = time.process_time() - cpu1
    done = time.perf_counter()
    ids = [s["scenario_id"] for s in samples]
    forecasts = torch.cat(y_hat) if y_hat else torch.zeros(0, 6, 60, 2)
    logits = torch.cat(pi) if pi else torch.zeros(0, 6)
    keep = set(spec["keep"])
    torch.save({sid: {"y_hat": forecasts[i].clone(), "pi": logits[i].clone()} for i, sid in enumerate(ids) if sid in keep},
               spec["out"])
    print(json.dumps({"scenarios": len(ids), "forecasts": int(forecasts.shape[0]), "notes": notes,
                      "phases": {"start-up": imported - start, "extract": extracted - imported,
                                 "model load": loaded - extracted, "forecast": done - loaded},
                      "extract_cpu_s": extract_cpu, "forecast_cpu_s": forecast_cpu}))


# ---- the parent ----

@dataclass
class Timed:
    """One side's round: wall and CPU seconds (children included), the load before and after, its phases."""

    wall_s: float = 0.0
    cpu_s: float = 0.0
    load_before: float = 0.0
    load_after: float = 0.0
    phases: dict[str, float] = field(default_factory=dict)
    scenarios: int = 0
    check: str = ""

    @property
    def load(self) -> str:
        """The 1-minute load average before -> after."""
        return f"{self.load_before:.1f} -> {self.load_after:.1f}"


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _pinned(cpu: int | None) -> Any:
    if cpu is None:
        return None
    return lambda: os.sched_setaffinity(0, {cpu})


def run_timed(argv: list[str], env: dict[str, str], cpu: int | None) -> tuple[subprocess.CompletedProcess[str], float, float]:
    """(the finished process, its wall seconds, its CPU seconds with its waited-for children)."""
    cpu0, wall0 = _children_cpu(), time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True, env=env, preexec_fn=_pinned(cpu))
    return done, time.perf_counter() - wall0, _children_cpu() - cpu0


class PaperSkipped(Exception):
    """The paper's code does not import from the paths given."""


def paper_round(args: argparse.Namespace, listing: Path, keep: list[str], out: Path, threads: int,
                env: dict[str, str], cpu: int | None, checkpoint: Path) -> tuple[Timed, dict[str, Any]]:
    """One run of the paper's side over the files of ``listing``; the sample's forecasts saved to ``out``."""
    spec = {"paper": str(args.paper), "deps": str(args.paper_deps) if args.paper_deps else "", "files": str(listing),
            "threads": threads, "keep": keep, "out": str(out), "checkpoint": str(checkpoint)}
    load = os.getloadavg()[0]
    done, wall, cpu_s = run_timed([sys.executable, str(Path(__file__).resolve()), "_paper-child", json.dumps(spec)], env, cpu)
    if done.returncode == SKIP_EXIT:
        raise PaperSkipped(done.stderr.strip().splitlines()[-1] if done.stderr.strip() else "the paper's code does not import")
    if done.returncode != 0:
        raise SystemExit(f"paper_e2e_bench: the paper's process failed (exit {done.returncode}):\n{done.stderr[-3000:]}")
    report = json.loads(done.stdout.strip().splitlines()[-1])
    return Timed(wall, cpu_s, load, os.getloadavg()[0], report["phases"], report["forecasts"]), report


def fmae_round(folder: Path, db: Path, threads: int, env: dict[str, str], cpu: int | None, checkpoint: Path,
               features_build: bool = False) -> Timed:
    """``fmae ingest av2`` (+ ``features build`` when asked) + ``predict`` of ``folder`` into the new database ``db``."""
    for stale in db.parent.glob(db.name + "*"):
        shutil.rmtree(stale) if stale.is_dir() else stale.unlink()
    fmae = [sys.executable, "-m", "fmae_eval"]
    steps = {
        "ingest av2": ["ingest", "av2", str(folder), "--db", str(db), "--workers", str(threads)],
        **({"features build": ["features", "build", "--db", str(db)]} if features_build else {}),
        "predict": ["predict", "--db", str(db), "--run", RUN, "--checkpoint", str(checkpoint), "--batch-size", str(BATCH)],
    }
    timed = Timed(load_before=os.getloadavg()[0])
    for name, step in steps.items():
        done, wall, cpu_s = run_timed(fmae + step, env, cpu)
        if done.returncode != 0:
            raise SystemExit(f"paper_e2e_bench: fmae {' '.join(step)} failed (exit {done.returncode}):\n{done.stderr[-3000:]}")
        timed.phases[name] = wall
        timed.wall_s += wall
        timed.cpu_s += cpu_s
    timed.load_after = os.getloadavg()[0]
    return timed


def compare(paper_file: Path, db: Path, expected: int) -> tuple[str, bool, int]:
    """fmae's stored forecasts of the paper's sample against the paper's, in the paper's (local) frame.

    Returns (a line, whether they agree, the number of scenarios fmae forecast in the run)."""
    import duckdb  # lazy: the parent's only
    import numpy as np
    import torch

    sys.path.insert(0, str(REPO))
    from fmae_eval.features import extract_batch  # lazy: the parent's only

    paper = torch.load(paper_file, weights_only=True)
    con = duckdb.connect(str(db), read_only=True)
    try:
        forecast = con.execute("select count(distinct scenario_id) from predictions where run = ?", [RUN]).fetchone()
        rows = con.execute(
            "select p.scenario_id, p.mode, p.probability, p.x, p.y from predictions p "
            "where p.run = ? and p.scenario_id in (select unnest(?::varchar[])) order by p.scenario_id, p.mode",
            [RUN, sorted(paper)]).fetchall()
        # each scenario's local frame (float64 origin and heading) from fmae's extractor: the run's database
        # need not hold the feature cache (fmae's side may skip `features build`)
        frames = {f.scenario_id: (f.origin_xy, f.theta) for f in extract_batch(con, sorted(paper))[0]}
    finally:
        con.close()
    count = int(forecast[0]) if forecast else 0
    ours: dict[str, dict[int, tuple[float, np.ndarray]]] = {}
    for sid, mode, probability, x, y in rows:
        (ox, oy), theta = frames[sid]
        dx, dy = np.asarray(x) - ox, np.asarray(y) - oy
        c, s = np.cos(theta), np.sin(theta)
        ours.setdefault(sid, {})[mode] = (probability, np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1))
    missing = sorted(set(paper) - set(ours))
    worst_m, worst_p, worst_id = 0.0, 0.0, ""
    for sid, theirs in paper.items():
        if sid in missing:
            continue
        modes = ours[sid]
        y_hat = theirs["y_hat"].double().numpy()
        probs = torch.softmax(theirs["pi"].double(), dim=-1).numpy()
        if sorted(modes) != list(range(y_hat.shape[0])):
            missing.append(sid)
            continue
        for k, (probability, local) in modes.items():
            err = float(np.abs(local - y_hat[k]).max())
            if err > worst_m:
                worst_m, worst_id = err, sid
            worst_p = max(worst_p, abs(probability - float(probs[k])))
    ok = not missing and worst_m <= TOLERANCE_M and worst_p <= TOLERANCE_P and count == expected
    line = (f"{len(paper)} scenarios compared: |fmae - paper| positions {worst_m:.1e} m (worst {worst_id or '-'}), "
            f"probabilities {worst_p:.1e} (tolerance {TOLERANCE_M:g} m, {TOLERANCE_P:g}); fmae forecast {count} of "
            f"{expected} scenarios{'; missing or incomplete in fmae: ' + ', '.join(missing[:5]) if missing else ''}: "
            f"{'OK' if ok else 'FAILED'}")
    return line, ok, count


def seeded_checkpoint(path: Path) -> Path:
    """fmae's forecasting model at the paper's default sizes, seeded as paper_bench seeds it, saved."""
    import torch  # lazy: the parent's only

    sys.path.insert(0, str(REPO))
    from fmae_eval.features import FEATURE_VERSION  # lazy: the parent's only
    from fmae_eval.models import save_checkpoint
    from fmae_eval.models.checkpoint import build_model

    torch.manual_seed(0)
    model = build_model("forecast")
    return save_checkpoint(path, model, "forecast", model.config, FEATURE_VERSION)


def sample_folder(files: list[Path], num: int, folder: Path) -> list[Path]:
    """Every k-th scenario of ``files`` (``num`` of them), its folder copied under ``folder``; their parquet files."""
    step = max(1, len(files) // max(1, num))
    chosen = files[::step][:num]
    if not folder.exists():
        partial = folder.with_name(folder.name + ".partial")
        shutil.rmtree(partial, ignore_errors=True)
        for f in chosen:
            shutil.copytree(f.parent, partial / f.parent.name)
        partial.rename(folder)
    return sorted(folder.rglob("scenario_*.parquet"))


def scenario_id(parquet: Path) -> str:
    """The scenario id the paper's loader gives a file (the last part of its name)."""
    return parquet.stem.split("_")[-1]


def _loads() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def main() -> None:
    """Runs the bench; results on stdout, progress on stderr."""
    if len(sys.argv) == 3 and sys.argv[1] == "_paper-child":
        paper_child(json.loads(sys.argv[2]))
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--paper", type=Path, help="root of a checkout of the paper's code (holds src/)")
    parser.add_argument("--paper-deps", type=Path, help="a folder with timm and natten installed (pip --target)")
    parser.add_argument("--scenarios", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=2, help="timed rounds per side and thread setting, interleaved")
    parser.add_argument("--threads", type=int, nargs="+", default=[2], help="thread settings, both sides alike")
    parser.add_argument("--features-build", action="store_true",
                        help="fmae's side runs `fmae features build` between ingest and predict")
    parser.add_argument("--check-scenarios", type=int, default=64, help="scenarios of the forecast check")
    parser.add_argument("--work", type=Path, help="keep the scenarios here (default: a temporary folder)")
    parser.add_argument("--shared", type=Path,
                        default=Path(os.environ.get("FMAE_SHARED_DATA", REPO.parent / "shared" / "data")))
    args = parser.parse_args()
    if args.paper is None or not (args.paper / "src" / "datamodule" / "av2_extractor.py").is_file():
        print("paper_e2e_bench: skipped: give --paper PATH, the root of a checkout of jchengai/forecast-mae (its src/ "
              "is imported from there), and --paper-deps PATH (timm and natten)")
        return
    args.paper = args.paper.resolve()
    args.paper_deps = args.paper_deps.resolve() if args.paper_deps else None
    from paper_preprocess_bench import prepare  # lazy: pulls in the scenario writers

    work = args.work or Path(tempfile.mkdtemp(prefix="paper-e2e-"))
    work.mkdir(parents=True, exist_ok=True)
    folder = work / f"scenarios-{args.scenarios}"
    files = prepare(folder, args.scenarios, args.shared)
    listing = work / "files.txt"
    listing.write_text("\n".join(str(f) for f in files))
    check_folder = work / f"check-{args.scenarios}-{args.check_scenarios}"
    check_files = sample_folder(files, args.check_scenarios, check_folder)
    check_listing = work / "check-files.txt"
    check_listing.write_text("\n".join(str(f) for f in check_files))
    keep = [scenario_id(f) for f in check_files]
    checkpoint = seeded_checkpoint(work / "seeded-forecast.ckpt")
    real = sum(1 for f in files if "real" in f.parts)
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, python {platform.python_version()}; load average "
          f"{_loads()}; {len(files)} scenarios ({real} copies of the real one, {len(files) - real} synthetic); "
          f"checkpoint: fmae's forecasting model at the paper's sizes, random weights, seed 0; fmae's side: ingest av2"
          f"{' + features build' if args.features_build else ''} + predict", flush=True)

    def env_for(threads: int) -> dict[str, str]:
        return {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads),
                "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "bench"), os.environ.get("PYTHONPATH", "")])}

    allowed = sorted(os.sched_getaffinity(0))
    db = work / "fmae-e2e.duckdb"
    # the forecast check, on the sample, before any timing (2 threads, or the first setting)
    threads0 = args.threads[0]
    cpu0 = allowed[0] if threads0 == 1 else None
    try:
        _, report = paper_round(args, check_listing, keep, work / "paper-check.pt", threads0, env_for(threads0), cpu0,
                                checkpoint)
    except PaperSkipped as exc:
        print(f"paper_e2e_bench: skipped: {exc}")
        return
    print(f"the paper's code: {args.paper} ({report['notes']})")
    fmae_round(check_folder, db, threads0, env_for(threads0), cpu0, checkpoint, args.features_build)
    line, ok, _ = compare(work / "paper-check.pt", db, len(check_files))
    print(f"forecast check before timing: {line}", flush=True)
    if not ok:
        raise SystemExit("paper_e2e_bench: fmae's forecasts differ from the paper's (above); no timing")

    results: dict[int, dict[str, list[Timed]]] = {}
    for threads in args.threads:
        cpu = allowed[0] if threads == 1 else None
        env = env_for(threads)
        sides: dict[str, list[Timed]] = {"paper": [], "fmae": []}
        results[threads] = sides
        for r in range(args.rounds):
            out = work / f"paper-round-{threads}-{r}.pt"
            timed, _ = paper_round(args, listing, keep, out, threads, env, cpu, checkpoint)
            sides["paper"].append(timed)
            print(f"  {threads} thread(s), round {r + 1}: paper {timed.wall_s:.1f} s wall, {timed.cpu_s:.1f} s CPU "
                  f"(load {timed.load})", file=sys.stderr, flush=True)
            ours = fmae_round(folder, db, threads, env, cpu, checkpoint, args.features_build)
            line, ok, ours.scenarios = compare(out, db, len(files))
            ours.check = line
            sides["fmae"].append(ours)
            print(f"  {threads} thread(s), round {r + 1}: fmae {ours.wall_s:.1f} s wall, {ours.cpu_s:.1f} s CPU "
                  f"(load {ours.load}); {line}", file=sys.stderr, flush=True)
            if not ok or timed.scenarios != len(files):
                raise SystemExit(f"paper_e2e_bench: a timed round did not do the same work: paper forecast "
                                 f"{timed.scenarios} of {len(files)}; {line}")

    print(f"\nper round ({len(files)} scenarios; CPU = user + system of the processes and their children)\n")
    print("| threads | round | side | wall s | CPU s | load before -> after | phases (wall s) |")
    print("|---|---|---|---|---|---|---|")
    for threads, sides in results.items():
        for r in range(args.rounds):
            for side in ("paper", "fmae"):
                t = sides[side][r]
                phases = ", ".join(f"{k} {v:.1f}" for k, v in t.phases.items())
                print(f"| {threads} | {r + 1} | {side} | {t.wall_s:.1f} | {t.cpu_s:.1f} | {t.load} | {phases} |")
    print(f"\n| end to end, {len(files)} scenarios (median of {args.rounds}) | paper | fmae | ratio |")
    print("|---|---|---|---|")
    for threads, sides in results.items():
        med = {side: (statistics.median(t.wall_s for t in ts), statistics.median(t.cpu_s for t in ts))
               for side, ts in sides.items()}
        label = f"{threads} thread{'s' * (threads > 1)}"
        (pw, pc), (fw, fc) = med["paper"], med["fmae"]
        print(f"| wall s, {label} | {pw:.1f} | {fw:.1f} | {pw / fw:.1f}x |")
        print(f"| CPU s, {label} | {pc:.1f} | {fc:.1f} | {pc / fc:.1f}x |")
        n = len(files)
        print(f"| wall ms per scenario, {label} | {1000 * pw / n:.1f} | {1000 * fw / n:.1f} | |")
        print(f"| scenarios/s, {label} | {n / pw:.1f} | {n / fw:.1f} | |")
    print(f"\nload average at the end {_loads()}; the paper's forecasts stay in memory (its code writes none), "
          "fmae's are stored in a new database file each round")
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
