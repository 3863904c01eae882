"""Table 1 in silico: per task, a `roboseek pipeline` run (its attention file and packages), then
`roboseek benchmark` on held-out seeds into one store, then the tables from the store alone.

For every task (default: every long-horizon task on its paper robot) this runs, in order:

1. ``roboseek pipeline --task T --robot R --out OUT/pipelines/T --trials 1 --no-video`` (reused
   where OUT/pipelines/T/attention.json exists; ``--rerun`` runs it again): the pipeline's wall
   time is read from its report;
2. ``roboseek benchmark --out OUT/bench --tasks <id> --robots R --methods roboseek [planner]
   --worlds proxy-real [sim] --packages-dir OUT/pipelines/T/packages --attention
   OUT/pipelines/T/attention.json --trials N --seed S`` (resumes: a cell already stored is read
   back), one task at a time because each task's packages are its own run's;
3. ``roboseek benchmark --tables-only --out OUT/bench``.

It prints, per task, roboseek's proxy-real success with its 95 % Wilson interval beside the
paper's real-robot figure, the planner's on the same seeds (the reference measured in the same
run, and their ratio; ``--no-planner`` leaves it out), the sim world's figure with ``--sim``, and
the pipeline's minutes (the issue's goal: <= 30). Writes OUT/table1.json and the benchmark's tables
(OUT/bench/table1.md, table2.md, fig5.md and their CSV and PNG).

    python bench/table1.py --out runs/table1 [--tasks PourMilk Barbecue] [--trials 20] [--sim]

The figures carry the benchmark's standing shortcut: the VLM stand-in projects the ground-truth
keypoint with the true camera (plus pixel noise and a wrong-part chance), docs/benchmark.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from roboseek_ms.eval.pipeline import tasks
from roboseek_ms.eval.store import STORE_NAME, Store
from roboseek_ms.eval.tables import PAPER_REAL, wilson

PAPER_ROBOT = {"DrawerPlacing": "kinova_gen3", "OvenPlacing": "kinova_gen3", "PourMilk": "kinova_gen3",
               "PourFood": "kinova_gen3", "Barbecue": "kinova_gen3", "ScoopCereal": "kinova_gen3",
               "DrawerPickOut": "piper", "MicrowavePlacing": "piper"}
"""The robot each task is on in the paper's Table 1."""


def roboseek(*args: str) -> None:
    cmd = [sys.executable, "-m", "roboseek_ms.cli", *args]
    print("$ roboseek " + " ".join(args), flush=True)
    subprocess.run(cmd, check=True)


def success(store: Store, env_id: str, robot: str, method: str, world: str) -> tuple[int, int] | None:
    rows = store.db.execute("SELECT SUM(success), COUNT(*) FROM trials WHERE task = ? AND robot = ? AND method = ? "
                            "AND world = ? AND variant = 'full'", (env_id, robot, method, world)).fetchone()
    return None if not rows or not rows[1] else (int(rows[0] or 0), int(rows[1]))


def fmt(ks) -> str:
    if ks is None:
        return "-"
    k, n = ks
    lo, hi = wilson(k, n)
    return f"{100 * k / n:.0f} % ({k}/{n}; {100 * lo:.0f}-{100 * hi:.0f})"


def main(argv=None) -> int:
    TASKS = tasks()
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--tasks", nargs="+", default=[t for t in PAPER_ROBOT if t in TASKS])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=20_000)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--sim", action="store_true", help="also the sim world (the run's reconstructed packages)")
    ap.add_argument("--no-planner", action="store_true", help="leave out the planner's reference cells")
    ap.add_argument("--rerun", action="store_true", help="run each task's pipeline again even where one is stored")
    a = ap.parse_args(argv)
    unknown = [t for t in a.tasks if t not in TASKS or t not in PAPER_ROBOT]
    if unknown:
        ap.error(f"--tasks: unknown task(s) {unknown}; valid: {[t for t in PAPER_ROBOT if t in TASKS]}")
    if a.trials < 1:
        ap.error(f"--trials must be at least 1, got {a.trials}")
    bench = a.out / "bench"
    rows = {}
    for task in a.tasks:
        robot, env_id = PAPER_ROBOT[task], TASKS[task][0]
        run = a.out / "pipelines" / task
        t0 = time.time()
        if a.rerun or not (run / "attention.json").is_file():
            roboseek("pipeline", "--task", task, "--robot", robot, "--out", str(run), "--trials", "1", "--no-video",
                     "--no-progress", *(["--overwrite"] if a.rerun else []))
        report = json.loads((run / "report.json").read_text()) if (run / "report.json").is_file() else {}
        methods = ["roboseek"] + ([] if a.no_planner else ["planner"])
        worlds = ["proxy-real"] + (["sim"] if a.sim else [])
        roboseek("benchmark", "--out", str(bench), "--tasks", env_id, "--robots", robot, "--methods", *methods,
                 "--worlds", *worlds, "--packages-dir", str(run / "packages"), "--attention", str(run / "attention.json"),
                 "--trials", str(a.trials), "--seed", str(a.seed), "--workers", str(a.workers), "--no-progress")
        wall = report.get("wall_time_s")  # None: the run wrote no report (it stopped after its attention file)
        rows[task] = {"env": env_id, "robot": robot, "pipeline_min": None if wall is None else round(wall / 60, 1),
                      "this_run_s": round(time.time() - t0, 1)}
    roboseek("benchmark", "--tables-only", "--out", str(bench))
    with Store(bench / STORE_NAME) as store:
        for r in rows.values():
            for method in ("roboseek", "planner"):
                for world in ("proxy-real", "sim"):
                    r[f"{method}/{world}"] = success(store, r["env"], r["robot"], method, world)
    print(f"\nTable 1 in silico: proxy-real, seeds {a.seed}-{a.seed + a.trials - 1} (95 % Wilson intervals)")
    print("| task | robot | roboseek proxy-real | paper real | planner proxy-real | roboseek / planner | roboseek sim "
          "| pipeline (min) |")
    print("|---|---|---|---|---|---|---|---|")
    for task, r in rows.items():
        rs, pl = r["roboseek/proxy-real"], r["planner/proxy-real"]
        ratio = "-" if not rs or not pl or not pl[0] else f"{(rs[0] / rs[1]) / (pl[0] / pl[1]):.2f}"
        paper = PAPER_REAL.get((task, r["robot"]))
        print(f"| {task} | {r['robot']} | {fmt(rs)} | {'-' if paper is None else f'{paper} %'} | {fmt(pl)} | {ratio} "
              f"| {fmt(r['roboseek/sim'])} | {'-' if r['pipeline_min'] is None else r['pipeline_min']} |")
    (a.out / "table1.json").write_text(json.dumps(rows, indent=1))
    print(f"\nwrote {a.out / 'table1.json'} and the tables in {bench}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
