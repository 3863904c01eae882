"""``roboseek reward-gen``: a step's task-completion reward written by a language model, validated,
into a reward file that ``roboseek cem`` and ``roboseek pipeline`` take (``--rewards``).

For each step asked (default: all of the task's):

1. **rollouts to score it on**: the step rolled out from its start state (``seed``'s episode, the
   steps before run by the executor with the unrefined keypoints) to its nominal keypoint
   (noise-free perception, or the task's nominal offset) and to points around it (``--perturbations``
   metres, each in a random direction), so that some succeed and some fail; where each rollout's
   step ends, the reward state (:mod:`roboseek_ms.rewardgen.runtime`) and the judge's success
   label are recorded (``--rollouts FILE`` keeps them: a rerun reads them);
2. **the prompt** (:mod:`roboseek_ms.rewardgen.prompt`): the task, its steps, the reward state and
   the hand-written rewards of the other steps (and tasks) as examples; the step's own hand-written
   reward is never shown;
3. **the model** (``--llm-command`` or ``--llm-url``/``--model``), its answer cached by prompt hash;
   with ``--attempts K``, a refused answer goes back to it with the rule that refused it;
4. **validation** (:mod:`roboseek_ms.rewardgen.sandbox`): the AST allow-list, a run in a limited
   child process on the recorded states, the result's type, and its AUC over the rollouts;
5. the accepted code with its provenance (model, prompt hash, validation figures) into ``--out``,
   the refused steps with their rule and line beside them.
"""

from __future__ import annotations

import inspect
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from roboseek_ms.cem.objective import prepare_step_start, rollout_candidates
from roboseek_ms.execute.reachers import REACHERS, load_reacher
from roboseek_ms.execute.robot import robot_view
from roboseek_ms.loop.refine_task import nominal_source, sim_pointer
from roboseek_ms.rewardgen.llm import AnswerCache, ChatModel, CommandModel, ask, default_cache_dir, extract_code
from roboseek_ms.rewardgen.prompt import Example, build_prompt, prompt_hash
from roboseek_ms.rewardgen.recordings import StepRollouts, read_rollouts, write_rollouts
from roboseek_ms.rewardgen.reward_file import code_hash, write_reward_file
from roboseek_ms.rewardgen.rules import RewardRejected
from roboseek_ms.rewardgen.runtime import StateReward, record_state
from roboseek_ms.rewardgen.sandbox import AUC_THRESHOLD, SandboxLimits, validate_reward
from roboseek_ms.tasks.registry import make_task_env, task_class, task_ids
from roboseek_ms.tasks.world import check_world
from roboseek_ms.utils.io import save_atomic

PERTURBATIONS = (0.0, 0.01, 0.03, 0.06, 0.1, 0.15)
"""m from the nominal keypoint, each in a random direction: near ones mostly succeed, far ones fail."""


def resolve_task(task: str) -> str:
    """``DrawerPlacing`` or ``RoboSeek-DrawerPlacing-v1`` -> the env id."""
    short = {i.removeprefix("RoboSeek-").removesuffix("-v1"): i for i in task_ids()}
    task = task.removeprefix("roboseek_ms:")
    if task in short:
        return short[task]
    if task in short.values():
        return task
    raise ValueError(f"--task: unknown task {task!r}; valid: {sorted(short)}")


# --------------------------------------------------------------------------- recorded rollouts
def record_step_rollouts(env, step_name: str, seeds, perturbations, reacher, seed: int = 0) -> StepRollouts:
    """The rollouts of step 1 of the module docstring, batched along dim 0 (one per rollout)."""
    u = env.unwrapped
    step = u.step_by_name(step_name)
    source = nominal_source(env, sim_pointer(env, 0.0, 0.0, seed))
    parts = []
    for v in seeds:
        start = prepare_step_start(env, step.name, v, reacher, source)
        start.restore(env)
        p0, _ = source(robot_view(env, v), step, start.memory)
        g = torch.Generator().manual_seed(1_000_003 * seed + v)
        dirs = torch.nn.functional.normalize(torch.randn(len(perturbations), 3, generator=g), dim=-1)
        rows = p0[0].float() + dirs * torch.tensor(perturbations, dtype=torch.float32)[:, None]
        states: list[dict] = []
        res = rollout_candidates(env, start, reacher, rows, list(range(len(rows))), 0.0, v,
                                 at_end=lambda e, into=states: into.append(record_state(e, u.REWARD_STATE)))
        state = {k: (torch.cat([s[k] for s in states]) if isinstance(states[0][k], torch.Tensor) else states[0][k])
                 for k in states[0]}
        parts.append(StepRollouts(state, torch.tensor([r[1] for r in res]), torch.tensor([r[0] for r in res],
                                                                                         dtype=torch.float64),
                                  [{"seed": v, "perturbation_m": float(d)} for d in perturbations]))
    out = parts[0]
    for p in parts[1:]:
        out = out + p
    return out


# --------------------------------------------------------------------------- prompts
def hand_written_examples(env, exclude_step: str) -> list[Example]:
    """The hand-written rewards (:class:`StateReward` without provenance) of ``env``'s other steps,
    and those the other tasks' modules define, as prompt examples."""
    u = env.unwrapped
    out, seen = [], set()
    for s in u.task_steps:
        if s.name != exclude_step and isinstance(s.reward, StateReward) and s.reward.provenance is None:
            out.append(Example(f"{u.spec.id}, step {s.name} (done: {s.doc})", s.reward.code))
            seen.add(id(s.reward.fn))
    for env_id in task_ids():
        if env_id == u.spec.id:
            continue
        module = sys.modules[task_class(env_id).__module__]
        for name, r in inspect.getmembers(module, lambda x: isinstance(x, StateReward)):
            if id(r.fn) not in seen:
                doc = inspect.getdoc(r.fn) or ""
                out.append(Example(f"{env_id}, {name} (over that task's reward state): {doc}", r.code))
    return out


def step_prompt(env, step_name: str) -> str:
    u = env.unwrapped
    return build_prompt(u.spec.id, type(u).__doc__, u.task_steps, step_name, u.REWARD_STATE,
                        hand_written_examples(env, step_name))


# --------------------------------------------------------------------------- the command
@dataclass(frozen=True)
class RewardGenCmd:
    """Have a language model write steps' task-completion rewards; validate them; write a reward file."""

    task: str = "DrawerPlacing"
    """Task name (``DrawerPlacing``) or env id."""
    robot: str = "kinova_gen3"
    step: tuple[str, ...] = ()
    """Steps to write rewards for (default: all of the task's)."""
    out: Path = Path("rewards.json")
    """The reward file (``roboseek cem --rewards``)."""
    llm_command: str | None = None
    """A program that reads the prompt on stdin and prints the answer (a local model runner, a script)."""
    llm_url: str | None = None
    """An OpenAI-compatible endpoint (``https://host/v1`` or its ``/chat/completions``); needs --model."""
    model: str | None = None
    api_key_env: str = "OPENAI_API_KEY"
    """The environment variable holding --llm-url's API key (never written anywhere)."""
    llm_timeout_s: float = 600.0
    cache_dir: Path | None = None
    """Where answers are cached by prompt hash (default: ``$ROBOSEEK_CACHE/reward-gen``)."""
    no_cache: bool = False
    """Ask the model even where an answer is cached (and cache nothing)."""
    rollouts: Path | None = None
    """Recorded rollouts to score on (``.json``): read where they hold the step, else recorded and
    added to this file."""
    world: str = "library"
    """Where the rollouts are recorded: ``library`` (ground-truth geometry, nothing to reconstruct)
    or ``sim`` (with --packages-dir)."""
    packages_dir: Path | None = None
    seeds: tuple[int, ...] = (0, 1, 2)
    """Episodes whose step start states the rollouts start from."""
    perturbations: tuple[float, ...] = PERTURBATIONS
    """m from the nominal keypoint, one rollout each per seed."""
    reacher: str = "ik"
    attempts: int = 1
    """Answers asked per step: after a refusal the model is asked again, shown its answer and the
    rule that refused it."""
    auc_threshold: float = AUC_THRESHOLD
    """A reward is kept only where its AUC (successes over failures) reaches this."""
    cpu_s: float = SandboxLimits.cpu_s
    memory_mb: int = SandboxLimits.memory_mb
    wall_s: float = SandboxLimits.wall_s
    report: Path | None = None

    def __post_init__(self):
        if (self.llm_command is None) == (self.llm_url is None):
            raise ValueError("give one model: --llm-command CMD or --llm-url URL --model M")
        if self.llm_url is not None and not self.model:
            raise ValueError("--llm-url needs --model")
        if Path(self.out).suffix != ".json" or (self.report is not None and Path(self.report).suffix != ".json"):
            raise ValueError(f"--out and --report must name .json files, got {str(self.out)!r}, {self.report}")
        if self.rollouts is not None and Path(self.rollouts).suffix != ".json":
            raise ValueError(f"--rollouts must name a .json file, got {str(self.rollouts)!r}")
        if self.attempts < 1:
            raise ValueError(f"--attempts must be >= 1, got {self.attempts}")
        if not 0.0 <= self.auc_threshold <= 1.0:
            raise ValueError(f"--auc-threshold must be in [0, 1], got {self.auc_threshold}")
        if not self.seeds or not self.perturbations or min(self.perturbations) < 0:
            raise ValueError(f"--seeds and --perturbations (m, >= 0) must not be empty, got {self.seeds}, "
                             f"{self.perturbations}")
        if self.reacher not in REACHERS:
            raise ValueError(f"--reacher: unknown reacher {self.reacher!r}; valid: {list(REACHERS)}")
        check_world(self.world)
        if self.world == "proxy-real":
            raise ValueError("--world proxy-real: rewards serve the sim world; record in 'library' or 'sim'")
        self.limits()

    def limits(self) -> SandboxLimits:
        return SandboxLimits(self.cpu_s, self.memory_mb, self.wall_s)

    def language_model(self):
        if self.llm_command is not None:
            return CommandModel(self.llm_command, self.llm_timeout_s)
        return ChatModel(self.llm_url, self.model, self.api_key_env, self.llm_timeout_s)


def _rollouts_for(cfg: RewardGenCmd, env, env_id: str, steps: list[str]) -> dict[str, StepRollouts]:
    have: dict[str, StepRollouts] = {}
    header = {"env": env_id, "robot": cfg.robot, "world": cfg.world, "quantities": [q.name for q in
                                                                                    env.unwrapped.REWARD_STATE]}
    if cfg.rollouts is not None and Path(cfg.rollouts).exists():
        old, have = read_rollouts(cfg.rollouts)
        if old.get("env") != env_id:
            raise ValueError(f"{cfg.rollouts}: field 'env' is {old.get('env')!r}, the task is {env_id!r}")
        header = {**old, "quantities": header["quantities"]}
    missing = [s for s in steps if s not in have]
    if missing:
        reacher = load_reacher(robot_view(env).facts, cfg.reacher)
        for s in missing:
            t0 = time.time()
            have[s] = record_step_rollouts(env, s, cfg.seeds, cfg.perturbations, reacher)
            print(f"[reward-gen] recorded {have[s].num_envs} rollouts of {s} ({int(have[s].success.sum())} "
                  f"successes, {time.time() - t0:.0f} s)", flush=True)
        header["seeds"], header["perturbations_m"] = list(cfg.seeds), list(cfg.perturbations)
        if cfg.rollouts is not None:
            write_rollouts(cfg.rollouts, header, have)
    return have


def feedback_prompt(prompt: str, code: str | None, e: RewardRejected) -> str:
    """The prompt again with the refused answer and why (Eureka's reward reflection, reduced to
    the validator's verdict)."""
    at = f", line {e.line}" if e.line else ""
    shown = f"```python\n{code.strip()}\n```\n" if code else ""
    return (f"{prompt}\n## Your previous answer was refused\n{shown}Rule '{e.rule}'{at}: {e.detail}\n"
            "Answer again, keeping to the rules.\n")


def generate_step(model, cache, prompt: str, quantities, rollouts: StepRollouts, cfg: RewardGenCmd,
                  where: str) -> dict:
    """Ask, extract, validate, up to ``cfg.attempts`` times (each refusal fed back); the reward
    file's entry: accepted (``code``, ``validation``) or refused (``rule``, ``line``, ``message``)."""
    history = []
    for attempt in range(1, cfg.attempts + 1):
        h = prompt_hash(prompt)
        t0 = time.time()
        answer, cached = ask(model, prompt, h, cache)
        entry = {"model": model.model_id, "prompt_sha256": h, "from_cache": cached,
                 "answer_s": round(time.time() - t0, 3), "attempts": attempt}
        code = None
        try:
            code = extract_code(answer)
            figures = validate_reward(code, quantities, rollouts, cfg.auc_threshold, cfg.limits(), where=where)
        except RewardRejected as e:
            history.append({"prompt_sha256": h, "rule": e.rule, "line": e.line, "message": e.detail})
            prompt = feedback_prompt(prompt, code, e)
            refused = {**entry, "rule": e.rule, "line": e.line, "message": e.detail, "code": code}
            continue
        return {**entry, "code": code, "code_sha256": code_hash(code), "validation": figures,
                "refused_before": history}
    return {**refused, "refused_before": history[:-1]}


def run_reward_gen(cfg: RewardGenCmd) -> dict:
    t_all = time.time()
    env_id = resolve_task(cfg.task)
    model = cfg.language_model()
    cache = None if cfg.no_cache else AnswerCache(cfg.cache_dir or default_cache_dir())
    env = make_task_env(env_id, cfg.robot, cfg.world, cfg.packages_dir)
    try:
        u = env.unwrapped
        steps = list(cfg.step) or u.step_names
        for s in steps:
            u.step_by_name(s)  # unknown names fail before any work
        if not u.REWARD_STATE:
            raise ValueError(f"{env_id} declares no reward state (REWARD_STATE): nothing a reward could read")
        prompts = {s: step_prompt(env, s) for s in steps}
        recorded = _rollouts_for(cfg, env, env_id, steps)
    finally:
        env.close()
    accepted, refused = {}, {}
    for s in steps:
        result = generate_step(model, cache, prompts[s], u.REWARD_STATE, recorded[s], cfg, where=f"step {s}")
        if "rule" in result:
            refused[s] = result
            print(f"[reward-gen] {s}: refused after {result['attempts']} attempt(s): rule '{result['rule']}'"
                  + (f" line {result['line']}" if result["line"] else "") + f": {result['message']}", flush=True)
            continue
        accepted[s] = result
        fig = result["validation"]
        print(f"[reward-gen] {s}: accepted, AUC {fig['auc']:.3f} (hand-written "
              f"{fig.get('auc_hand_written', float('nan')):.3f}), validated in {fig['validation_s']:.2f} s",
              flush=True)
    header = {"env": env_id, "robot": cfg.robot, "model": model.model_id, "rollouts": str(cfg.rollouts) if cfg.rollouts
              else None, "world": cfg.world}
    write_reward_file(cfg.out, header, accepted, refused)
    rep = {"command": "reward-gen", **header, "out": str(cfg.out), "accepted": sorted(accepted),
           "refused": {k: {f: v[f] for f in ("rule", "line", "message")} for k, v in refused.items()},
           "validation": {k: v["validation"] for k, v in accepted.items()},
           "prompt_sha256": {k: prompt_hash(p) for k, p in prompts.items()}, "wall_time_s": round(time.time() - t_all, 1),
           "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}}
    if cfg.report is not None:
        save_atomic(rep, Path(cfg.report))
    return rep


def summary(rep: dict) -> str:
    lines = [f"reward-gen {rep['env']} ({rep['model']}): {len(rep['accepted'])} accepted, {len(rep['refused'])} "
             f"refused -> {rep['out']} ({rep['wall_time_s']:.0f} s)"]
    for s, v in rep["validation"].items():
        lines.append(f"  {s:14s} AUC {v['auc']:.3f} over {v['rollouts']} rollouts ({v['successes']} successes), "
                     f"validated in {v['validation_s']:.2f} s")
    for s, r in rep["refused"].items():
        at = f" line {r['line']}" if r["line"] else ""
        lines.append(f"  {s:14s} refused, rule '{r['rule']}'{at}: {r['message']}")
    return "\n".join(lines)
