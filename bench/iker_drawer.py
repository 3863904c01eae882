"""IKER (baselines/iker) on Drawer Placing (Gen3) in one world through the harness: N trials.

The same harness, seeds, VLM stand-in (4 px, 10 % wrong parts) and judge as ``roboseek eval``;
besides the harness's per-step success it records, per trial, the method's stage log (each
stage's control steps, whether its done predicate held, the gripper's reading) and the re-issues,
and the method's training budget and wall time (prepare). Prints the task and per-step success.

    python bench/iker_drawer.py [--trials 10] [--seed 20000] [--world proxy-real] [--report bench_out/iker.json]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from roboseek_ms.eval.task import EvalCmd, TaskTrials
from roboseek_ms.utils.io import save_atomic


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seed", type=int, default=20_000)
    ap.add_argument("--world", default="proxy-real")
    ap.add_argument("--report", type=Path, default=Path("bench_out/iker.json"))
    a = ap.parse_args(argv)
    cfg = EvalCmd(method="iker", world=a.world, trials=a.trials, seed=a.seed, progress=False)
    t0 = time.time()
    rows = []
    with TaskTrials(cfg) as tt:
        prepared, t_prep = tt.prepared, time.time() - t0
        print(f"prepare: {t_prep:.0f} s, from cache: {prepared['from_cache']}, env steps {prepared['env_steps_total']}, "
              f"training {prepared['train_wall_s']} s", flush=True)
        names = list(tt.env.unwrapped.step_names)
        for i in range(a.trials):
            t1 = time.time()
            trial = tt.run(i)
            last = getattr(tt.method, "last_trial", {}) or {}
            trial["iker"] = {"stages": last.get("stages", []), "reissued": last.get("reissued", {})}
            trial["wall_s"] = time.time() - t1
            rows.append(trial)
            print(f"seed {trial['seed']}: success {trial['success']}, steps {trial['step_success']}, "
                  f"reissued {trial['iker']['reissued']}, {trial['wall_s']:.0f} s", flush=True)
    step_success = {n: float(np.mean([t["step_success"].get(n, False) for t in rows])) for n in names}
    rep = {"method": "iker", "world": a.world, "seed": a.seed, "trials": a.trials,
           "success_rate": float(np.mean([t["success"] for t in rows])), "step_success": step_success,
           "prepared": prepared, "prepare_wall_s": t_prep, "wall_time_s": time.time() - t0, "rows": rows}
    save_atomic(rep, a.report)
    print(f"iker {a.world}: success {100 * rep['success_rate']:.0f} % over {a.trials} trials from seed {a.seed}; "
          + ", ".join(f"{k} {100 * v:.0f} %" for k, v in step_success.items()) + f"; wall {rep['wall_time_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
