"""Preprocessing against the paper's own code: `python bench/paper_preprocess_bench.py --paper PATH [--scenarios 400]`.

The paper (jchengai/forecast-mae) turns each scenario's parquet and map JSON into its model inputs
with `src.datamodule.av2_extractor.Av2Extractor`; fmae does the same work as `fmae ingest av2`
(parquet + map JSON into DuckDB tables) followed by `fmae features build` (the model inputs, cached in
the same file). This bench runs both on the same scenario files, in fresh processes that time only the
work (imports and start-up excluded), the two interleaved round by round (paper, fmae, paper, fmae, ...)
so that a change in the shared machine's load falls on both, and reports CPU milliseconds per scenario
(the process's own threads, DuckDB's included, plus the reader processes ingest waits for) and wall
milliseconds per scenario, with their ratio. Start-up is left out on both sides alike: the paper's child
imports its extractor (av2, pandas, torch) and builds it, fmae's imports the modules the two commands
use and pandas (which pyarrow and DuckDB import on first use) and creates the database file; each
side's start-up CPU is printed beside the figures. Both run on one core (torch and DuckDB limited to one
thread, one ingest reader), which is the per-core figure issue 27 asks for.

Before timing, the two outputs of every scenario are compared: agent and lane counts, the agents'
local positions (`x_positions`), their padding masks and the lanes' local centerlines
(`lane_positions`), to 1e-3 m (the paper computes in float32).

PATH is a checkout of the paper's code (its root, which holds `src/`): it is imported from there at run
time, never copied into this repository. Its extractor needs av2, torch and pandas, which fmae's
environment has. Without `--paper` the bench says so and exits 0.

`--baseline PATH`: another checkout of fmae (say main's, for a before/after) timed in the same
interleaved rounds as a third side.

Scenarios: half copies of the real AV2 scenario under new ids (`FMAE_SHARED_DATA`, when present), half
synthetic ones from `fmae synth` (seed 2024); `--work DIR` keeps them between runs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bench"))
sys.path.insert(0, str(REPO))

TOLERANCE_M = 1e-3

# The child processes: each prints one JSON line with the CPU and wall seconds of its work alone.
PAPER_CHILD = r"""
import json, os, resource, sys, time
from pathlib import Path
sys.path.insert(0, sys.argv[1])
import torch
torch.set_num_threads(1)
from src.datamodule.av2_extractor import Av2Extractor
files = [Path(p) for p in Path(sys.argv[2]).read_text().split()]
out = sys.argv[3] if len(sys.argv) > 3 else None
extractor = Av2Extractor(mode="train")
startup = time.process_time()
cpu0, wall0 = time.process_time(), time.perf_counter()
samples = [extractor.get_data(f) for f in files]
cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
if out:
    keep = ("x_positions", "x_padding_mask", "lane_positions", "lane_padding_mask")
    torch.save({s["scenario_id"]: {k: s[k] for k in keep} for s in samples}, out)
print(json.dumps({"cpu_s": cpu, "wall_s": wall, "scenarios": len(samples), "startup_cpu_s": startup}))
"""

FMAE_CHILD = r"""
import json, os, resource, sys, time
from pathlib import Path
os.environ.setdefault("OMP_NUM_THREADS", "1")
import torch
torch.set_num_threads(1)
from fmae_eval import api
from fmae_eval.database.db import Database
# start-up, as the paper's side imports its extractor (and with it av2, pandas, torch) before timing: the
# modules the two commands import on first use, and pandas, which pyarrow and DuckDB import on their first
# conversion (a fixed cost per process; run after run the same, whatever the number of scenarios)
import pandas  # noqa: F401
import fmae_eval.features.cache, fmae_eval.features.dataset, fmae_eval.ingest.loop  # noqa: E401
import fmae_eval.sources.av2.source, fmae_eval.sources.registry  # noqa: E401
folder, db, out = Path(sys.argv[1]), Path(sys.argv[2]), (sys.argv[3] if len(sys.argv) > 3 else None)
database = Database(db)
con = database.connect(read_only=False)
con.execute("set threads = 1")
con.close()
def children_cpu():
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime
startup = time.process_time()
cpu0, child0, wall0 = time.process_time(), children_cpu(), time.perf_counter()
summary = api.ingest([folder], db, workers=1)
api.build_features(db)
cpu = time.process_time() - cpu0 + children_cpu() - child0
wall = time.perf_counter() - wall0
if out:
    from fmae_eval.features.dataset import load_features
    con = database.connect(read_only=True)
    ids = [r[0] for r in con.execute("select scenario_id from scenarios").fetchall()]
    keep = ("x_positions", "x_padding_mask", "lane_positions", "lane_padding_mask")
    torch.save({s["scenario_id"]: {k: s[k] for k in keep} for s in load_features(con, ids)}, out)
print(json.dumps({"cpu_s": cpu, "wall_s": wall, "scenarios": summary.ingested, "startup_cpu_s": startup}))
"""


def prepare(folder: Path, num: int, shared: Path) -> list[Path]:
    """`num` scenario folders under `folder` (kept if already there); returns their parquet files."""
    from ingest_bench import REAL_ID, copies_of_real, synthetic

    if not folder.exists():
        real = num // 2 if (shared / "av2" / "forecasting" / REAL_ID).exists() else 0
        partial = folder.with_name(folder.name + ".partial")
        shutil.rmtree(partial, ignore_errors=True)
        if real:
            copies_of_real(shared, partial / "real", real)
        synthetic(partial / "synthetic", num - real)
        partial.rename(folder)
    return sorted(folder.rglob("scenario_*.parquet"))


def run_child(code: str, args: list[str], env: dict[str, str]) -> dict[str, float]:
    """Runs one child and returns its JSON line; a failure stops the bench with the child's stderr."""
    done = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env)
    if done.returncode != 0:
        raise SystemExit(f"a bench child failed (exit {done.returncode}):\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def compare(paper_file: Path, fmae_file: Path) -> str:
    """One line: how far fmae's inputs are from the paper's over every scenario; exits if beyond tolerance."""
    import torch

    paper, ours = torch.load(paper_file), torch.load(fmae_file)
    if set(paper) != set(ours):
        raise SystemExit(f"different scenarios: {len(set(paper) ^ set(ours))} in one output only")
    worst = 0.0
    for scenario, p in paper.items():
        o = ours[scenario]
        for key in ("x_positions", "lane_positions"):
            a, b = p[key].double(), o[key].double()
            if a.shape != b.shape:
                raise SystemExit(f"scenario {scenario}: {key} {tuple(a.shape)} (paper) vs {tuple(b.shape)} (fmae)")
            worst = max(worst, float((a - b).abs().max()) if a.numel() else 0.0)
        for key in ("x_padding_mask", "lane_padding_mask"):
            if not torch.equal(p[key].bool(), o[key].bool()):
                raise SystemExit(f"scenario {scenario}: {key} differs")
    if worst > TOLERANCE_M:
        raise SystemExit(f"inputs differ by up to {worst:.2e} m (tolerance {TOLERANCE_M:g} m)")
    return f"{len(paper)} scenarios: same agents and lanes, same padding, positions within {worst:.1e} m"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--paper", type=Path, help="root of a checkout of the paper's code (holds src/)")
    parser.add_argument("--scenarios", type=int, default=400)
    parser.add_argument("--rounds", type=int, default=3, help="timed rounds per side, interleaved")
    parser.add_argument("--work", type=Path, help="keep the scenarios here (default: a temporary folder)")
    parser.add_argument("--baseline", type=Path,
                        help="another checkout of fmae (its root) timed in the same rounds, for a before/after")
    parser.add_argument("--shared", type=Path,
                        default=Path(os.environ.get("FMAE_SHARED_DATA", REPO.parent / "shared" / "data")))
    args = parser.parse_args()
    if args.paper is None or not (args.paper / "src" / "datamodule" / "av2_extractor.py").exists():
        print("skipped: give --paper PATH, the root of a checkout of jchengai/forecast-mae (its src/ is imported "
              "from there)", file=sys.stderr)
        return

    work = args.work or Path(tempfile.mkdtemp(prefix="paper-preprocess-"))
    files = prepare(work / f"scenarios-{args.scenarios}", args.scenarios, args.shared)
    listing = work / "files.txt"
    listing.write_text("\n".join(str(f) for f in files))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, python {platform.python_version()}; "
          f"load average {' '.join(Path('/proc/loadavg').read_text().split()[:3])}; {len(files)} scenarios "
          f"({sum(1 for f in files if 'real' in f.parts)} copies of the real one), one core each side")

    def fmae_round(keep: Path | None = None, repo: Path = REPO) -> dict[str, float]:
        db = work / "fmae.duckdb"
        for stale in work.glob("fmae.duckdb*"):
            stale.unlink()
        side_env = {**env, "PYTHONPATH": f"{repo}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
        return run_child(FMAE_CHILD, [str(work / f"scenarios-{args.scenarios}"), str(db), *([str(keep)] if keep else [])],
                         side_env)

    paper_out, fmae_out = work / "paper.pt", work / "fmae.pt"
    run_child(PAPER_CHILD, [str(args.paper), str(listing), str(paper_out)], env)
    fmae_round(fmae_out)
    print("equal inputs: " + compare(paper_out, fmae_out))

    sides = ["paper", "fmae", *(["baseline"] if args.baseline else [])]
    timings: dict[str, list[dict[str, float]]] = {side: [] for side in sides}
    for _ in range(args.rounds):
        timings["paper"].append(run_child(PAPER_CHILD, [str(args.paper), str(listing)], env))
        timings["fmae"].append(fmae_round())
        if args.baseline:
            timings["baseline"].append(fmae_round(repo=args.baseline))
    per = {side: {kind: statistics.median(r[f"{kind}_s"] / r["scenarios"] for r in rounds) * 1000
                  for kind in ("cpu", "wall")} for side, rounds in timings.items()}
    extra = f" {'baseline':>9} {'ratio':>7}" if args.baseline else ""
    print(f"{'preprocessing, ms per scenario on one core':44} {'paper':>9} {'fmae':>9} {'ratio':>7}{extra}")
    for kind in ("cpu", "wall"):
        p, f = per["paper"][kind], per["fmae"][kind]
        row = f"{kind:44} {p:9.2f} {f:9.2f} {p / f:6.1f}x"
        if args.baseline:
            b = per["baseline"][kind]
            row += f" {b:9.2f} {p / b:6.1f}x"
        print(row)
    startup = {side: statistics.median(r["startup_cpu_s"] for r in rounds) for side, rounds in timings.items()}
    print(f"start-up before the timed work, CPU s per process (not in the figures): paper {startup['paper']:.2f} "
          f"(imports, extractor), fmae {startup['fmae']:.2f} (imports, the database file created)")
    print(f"(median of {args.rounds} interleaved rounds; fmae = ingest av2 + features build"
          f"{f'; baseline = the same from {args.baseline}' if args.baseline else ''}; load average at the end "
          f"{' '.join(Path('/proc/loadavg').read_text().split()[:3])})")
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
