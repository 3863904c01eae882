"""Generated reward code: validation time per program, AUC per step, and CEM with replayed rewards.

1. For each of Drawer Placing's steps, on recorded rollouts (``--rollouts``, default the tests'
   ``tests/data/drawer_placing_rollouts.json``): the hand-written reward replayed as generated code
   and a sound alternative (the tests' stub's ``good`` program) through the whole validation (AST,
   sandboxed run, result checks, AUC), with the time of each stage; the AUC of a naive reward that
   measures the wrong thing or only part of it (``NAIVE``); the hostile programs of the
   tests with the rule that refused each and the time it took. The reference: the hand-written
   reward's AUC on the same rollouts.
2. With ``--cem``: ``roboseek cem`` on ``--step`` twice from the same seed, once with the
   hand-written rewards and once with a reward file holding them as generated code (validated as
   reward-gen validates), and whether the two results are equal (the issue's figure).

    python bench/reward_gen.py [--cem] [--step grasp_handle]

Writes ``bench_out/reward_gen.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from roboseek_ms.loop.commands import CemCmd, run_cem_cmd
from roboseek_ms.rewardgen.recordings import read_rollouts
from roboseek_ms.rewardgen.reward_file import code_hash, write_reward_file
from roboseek_ms.rewardgen.rules import RewardRejected
from roboseek_ms.rewardgen.sandbox import run_in_sandbox, validate_reward
from roboseek_ms.rewardgen.score import ranking_auc
from roboseek_ms.tasks.kinova_gen3 import drawer_placing as dp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
import stub_llm  # noqa: E402

NAIVE = {"grasp_handle": "-s.tcp_to_surface('drawer')", "open_drawer": "s.grasped('drawer').float()",
         "grasp_banana": "-s.tcp_to_surface('banana')", "place_banana": "-s.banana_to_tray",
         "close_drawer": "-s.tcp_to_surface('drawer')"}
"""Plausible rewards that measure the wrong thing or part of it: what the AUC can and cannot tell."""


def validation_figures(rollouts: Path) -> dict:
    _, recorded = read_rollouts(rollouts)
    out = {"steps": {}, "hostile": {}}
    for step, r in recorded.items():
        row = {}
        for who, code in (("replayed", getattr(dp, f"reward_{step}").code),
                          ("good", f"def reward(s):\n    {stub_llm.GOOD[step]}\n")):
            t0 = time.perf_counter()
            fig = validate_reward(code, dp.REWARD_STATE, r, where=f"step {step}")
            row[who] = {"auc": fig["auc"], "ast_s": fig["ast_s"], "sandbox_s": fig["sandbox_s"],
                        "total_s": round(time.perf_counter() - t0, 3)}
        naive = f"def reward(s):\n    return {NAIVE[step]}\n"
        row["naive"] = {"code": NAIVE[step], "auc": ranking_auc(run_in_sandbox(naive, dp.REWARD_STATE, r), r.success)}
        row["auc_hand_written_reference"] = fig["auc_hand_written"]
        row["rollouts"], row["successes"] = r.num_envs, int(r.success.sum())
        out["steps"][step] = row
        print(f"{step:14s} {r.num_envs} rollouts ({row['successes']} successes)  AUC replayed "
              f"{row['replayed']['auc']:.3f} (hand-written {row['auc_hand_written_reference']:.3f}), good "
              f"{row['good']['auc']:.3f}, naive {row['naive']['auc']:.3f} ({NAIVE[step]}); validation {row['replayed']['total_s']:.2f} s / {row['good']['total_s']:.2f} s "
              f"(AST {1000 * row['good']['ast_s']:.1f} ms, sandbox {row['good']['sandbox_s']:.2f} s)")
    r = recorded["open_drawer"]
    for name, code in stub_llm.HOSTILE.items():
        t0 = time.perf_counter()
        try:
            validate_reward(code, dp.REWARD_STATE, r)
            rule = None
        except RewardRejected as e:
            rule = e.rule
        out["hostile"][name] = {"rule": rule, "seconds": round(time.perf_counter() - t0, 3)}
        print(f"  hostile {name:14s} refused by {rule!s:16s} in {out['hostile'][name]['seconds']:.3f} s")
    totals = [v[w]["total_s"] for v in out["steps"].values() for w in ("replayed", "good")]
    out["validation_s_median"] = statistics.median(totals)
    print(f"validation per accepted program: median {out['validation_s_median']:.2f} s (min {min(totals):.2f}, "
          f"max {max(totals):.2f}); the sandbox's child start-up (python -I, torch import) is most of it")
    return out


def cem_equality(step: str, rollouts: Path, seed: int, m: int, iters: int) -> dict:
    _, recorded = read_rollouts(rollouts)
    code = getattr(dp, f"reward_{step}").code
    fig = validate_reward(code, dp.REWARD_STATE, recorded[step])
    tmp = Path(tempfile.mkdtemp())
    write_reward_file(tmp / "replay.json", {"env": dp.ENV_ID, "model": "replay of the hand-written rewards"},
                      {step: {"code": code, "code_sha256": code_hash(code), "model": "replay", "validation": fig}}, {})
    reps = {}
    for who, rewards in (("hand-written", None), ("replayed", tmp / "replay.json")):
        cfg = CemCmd(step=step, world="library", seed=seed, m=m, k=1, iters=iters, validation_scenes=0,
                     rollout_workers=0, rewards=rewards, progress=False)
        t0 = time.time()
        reps[who] = run_cem_cmd(cfg)
        print(f"cem {step} ({who}): mean {['%.5f' % x for x in reps[who]['mean_final']]}, return "
              f"{reps[who]['return_prior']:.4f} -> {reps[who]['return_final']:.4f} ({time.time() - t0:.0f} s)")
    keys = ("mean_prior", "mean_final", "return_prior", "return_final", "return_basis", "accepted")
    equal = all(reps["hand-written"][k] == reps["replayed"][k] for k in keys)
    print(f"CEM with the replayed rewards equals the hand-written run: {equal}")
    return {"step": step, "seed": seed, "m": m, "iters": iters, "equal": equal,
            **{who: {k: r[k] for k in keys} for who, r in reps.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rollouts", type=Path, default=ROOT / "tests" / "data" / "drawer_placing_rollouts.json")
    ap.add_argument("--cem", action="store_true", help="also run CEM twice (about a minute a run)")
    ap.add_argument("--step", default="grasp_handle")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--m", type=int, default=4)
    ap.add_argument("--iters", type=int, default=2)
    args = ap.parse_args()
    out = validation_figures(args.rollouts)
    if args.cem:
        out["cem"] = cem_equality(args.step, args.rollouts, args.seed, args.m, args.iters)
    Path("bench_out").mkdir(exist_ok=True)
    Path("bench_out/reward_gen.json").write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
