"""CEM on one step of a long-horizon task (``roboseek cem``): Algorithm 1 with physics rollouts.

1. The env is reset with ``seed``; the steps before the chosen one run with the executor (their
   keypoints from ``residuals``, else the env's own), and that state is the start of every rollout.
2. The prior: the noisy oracle in its 3-D mode (``--prior-noise`` metres per axis) proposes the
   step's keypoint; the attention space is N(mu0, Sigma0) over the keypoint's position (D=3, world
   frame), with Sigma0 = max(prior_noise, 1 cm)^2 I; the orientation stays the prior's.
3. Each candidate is rolled out ``n`` times from the restored start state (``n > 1`` adds
   ``rollout_qpos_noise`` to the arm joints, like the env's reset noise): the step's motion to the
   candidate, stopped on the step's success predicate or budget; its return is the step's
   task-completion reward when the step ends, less ``reach_gap_weight`` times the step's reach
   gap (m; :class:`roboseek_ms.execute.executor.StepOutcome`): how far the TCP stayed from the
   candidate. The task reward alone is nearly flat over candidates that still end in a grasp:
   the closing fingers centre the hand on a handle up to about 2 cm off (it is shoved 15 mm), so
   CEM ended 17-27 mm from the handle; a candidate the hand cannot stay at now costs its miss.
   Grasp steps only (gripper ``open_then_close``): the other steps' rewards measure their outcome
   (the drawer's opening, the banana in the tray), and for a push the gap counts against the
   keypoint itself, which lies on the surface the fingers stop at (measured: close_drawer's
   keypoint 38 mm; CEM then aimed 45 mm out, which shut the drawer in CEM's scene and left it
   2-3 cm open in 4 of 10 others).
4. The prior's and the final mean's rollouts, and the step's own keypoint's, are judged the same
   way for the report.

The CPU simulator holds one env per process, so the m*n rollouts of an iteration are shared
between this process and ``--rollout-workers`` worker processes, each with its own env at the
same start state (:mod:`roboseek_ms.cem.pool`); within a process they run one after another.
Rolling them out together in the GPU simulator's sub-scenes is not built: no GPU was at hand
to test it on.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from roboseek_ms.cem.optimizer import CEMConfig, GaussianSpace, cross_entropy_method, plot_history, save_history
from roboseek_ms.utils.io import save_atomic


@dataclass(frozen=True)
class CemCmd:
    """Refine one step's attention space with CEM in simulation; write a JSON report."""

    env: str = "RoboSeek-DrawerPlacing-v1"
    robot: str = "kinova_gen3"
    step: str = "grasp_handle"
    prior_noise: float = 0.03
    """Standard deviation, per axis, of the noisy oracle's 3D error (metres)."""
    seed: int = 0
    world: str = "sim"
    packages_dir: Path | None = None
    """A folder with reconstructed packages (``drawer_cabinet/``, ``banana/``) for the sim world."""
    m: int = 12
    n: int = 1
    k: int = 3
    iters: int = 6
    eps: float = 1e-6
    noise_std: float = 0.02
    """Noisy CEM's extra std (m), decaying by --noise-decay per iteration; 0 (with
    --keep-elites 0) gives the paper's update."""
    noise_decay: float = 0.7
    keep_elites: int = 1
    """Elites carried, with their returns, into the next iteration's selection (0: none). The
    defaults (0.02 m, 0.7, 1) bring a 3 cm prior within 1 cm in 95 % of ``bench/cem_budget.py``'s
    runs at 72 rollouts, against 84 % with 0.01 m, 0.8 and none."""
    reacher: str = "ik"
    """ik (scripted IK; the default, see ``roboseek eval --help``), auto (the actuator inside its
    training spaces, IK elsewhere) or actuator."""
    checkpoint: Path | None = None
    """Actuator checkpoint (default: the packaged one of --robot)."""
    finetune_steps: int = 0
    """Fine-tune the actuator around the prior first (DAgger on the kinematic twin, uniform over
    the prior's 2-sigma box), this many twin steps; 0: the actuator as it is."""
    rollout_qpos_noise: float = 0.005
    reach_gap_weight: float = 1.0
    """Weight of the reach gap (how far the TCP stayed from the candidate, m; for a grasp, at least
    where the hand ended once the fingers closed) in CEM's return on grasp steps; 0: the task
    reward alone. The other steps always use their task reward alone."""
    rollout_workers: int = -1
    """Worker processes that share each iteration's rollouts with this one (the CPU simulator
    holds one env per process); -1: one per spare core, at most 3; 0: all in this process."""
    report: Path | None = None
    """JSON report; the history goes beside it (``<report>.history.json`` and ``.png``)."""
    progress: bool = True

    def __post_init__(self):
        if self.prior_noise < 0:
            raise ValueError(f"--prior-noise must be >= 0 metres, got {self.prior_noise}")
        if self.reach_gap_weight < 0:
            raise ValueError(f"--reach-gap-weight must be >= 0, got {self.reach_gap_weight}")
        if self.finetune_steps < 0:
            raise ValueError(f"--finetune-steps must be >= 0, got {self.finetune_steps}")
        if self.rollout_workers < -1:
            raise ValueError(f"--rollout-workers must be >= -1 (-1: auto), got {self.rollout_workers}")
        self.cem_config()

    def cem_config(self) -> CEMConfig:
        return CEMConfig(m=self.m, n=self.n, k=self.k, max_iters=self.iters, eps=self.eps, noise_std=self.noise_std,
                         noise_decay=self.noise_decay, keep_elites=self.keep_elites, seed=self.seed)


class EnvSnapshot:
    """The physical state of all sub-scenes, the controllers' joint targets and the task's step
    index and pending (delayed) action, to restart rollouts from."""

    def __init__(self, env):
        u = env.unwrapped
        self.state = {k: _clone(v) for k, v in u.get_state_dict().items()}
        self.targets = {n: (_c(c, "_start_qpos"), _c(c, "_target_qpos")) for n, c in u.agent.controller.controllers.items()}
        self.step_index = u.step_index.clone() if hasattr(u, "step_index") else None
        self.pending = (u._pending_action.clone(), u._pending_valid.clone()) if getattr(u, "_pending_action", None) is not None else None
        self.elapsed = u._elapsed_steps.clone()

    def restore(self, env, qpos_noise: float = 0.0, generator: torch.Generator | None = None) -> None:
        u = env.unwrapped
        u.set_state_dict({k: _clone(v) for k, v in self.state.items()})
        if qpos_noise > 0:
            q = u.agent.robot.get_qpos().clone()
            n = len(u.agent.arm_joint_names)
            q[:, :n] += torch.randn(q.shape[0], n, generator=generator).to(q.device) * qpos_noise
            u.agent.robot.set_qpos(q)
        for name, c in u.agent.controller.controllers.items():
            start, target = self.targets[name]
            if target is not None:
                c._start_qpos, c._target_qpos = start.clone(), target.clone()
                c.set_drive_targets(c._target_qpos)
        if self.step_index is not None:
            u.step_index = self.step_index.clone()
        if self.pending is not None:
            u._pending_action, u._pending_valid = self.pending[0].clone(), self.pending[1].clone()
        u._elapsed_steps = self.elapsed.clone()
        if u.gpu_sim_enabled:
            u.scene._gpu_apply_all()
            u.scene.px.gpu_update_articulation_kinematics()
            u.scene._gpu_fetch_all()


def _c(ctrl, attr):
    v = getattr(ctrl, attr, None)
    return None if v is None else v.clone()


def _clone(v):
    if isinstance(v, dict):
        return {k: _clone(x) for k, x in v.items()}
    return v.clone() if isinstance(v, torch.Tensor) else v


def make_task_env(env_id: str, robot: str, world: str = "sim", packages_dir: Path | None = None,
                  render: bool = False, **kw):
    """The task env on the CPU simulator, with reconstructed packages from ``packages_dir``."""
    from roboseek_ms.eval.video import make_env

    extra = dict(kw)
    if packages_dir is not None:
        extra["packages"] = package_dirs(packages_dir)
    if render:
        extra["render_mode"] = "rgb_array"
    return make_env(env_id, robot, obs_mode="state_dict", sim_backend="physx_cpu", world=world, **extra)


def package_dirs(root: Path) -> dict[str, Path]:
    """``root/<object>`` for the task's objects (DrawerPlacing: drawer_cabinet, banana)."""
    from roboseek_ms.tasks.drawer_placing import OBJECTS

    root = Path(root)
    missing = [c for c in OBJECTS if not (root / c / "asset.json").exists()]
    if missing:
        raise FileNotFoundError(f"{root}: no package for {missing} (want {[str(root / c) for c in OBJECTS]})")
    return {c: root / c for c in OBJECTS}


def load_reacher(env, kind: str, robot: str, checkpoint: Path | None = None, extra_spaces=()):
    """The executor's reacher; the actuator's training spaces are its robot's default Reach
    attention space plus ``extra_spaces`` (where it was fine-tuned)."""
    from roboseek_ms.execute.executor import make_reacher

    if kind == "ik":
        return make_reacher(env, "ik")
    from roboseek_ms.policy.checkpoint import load_actuator, packaged_checkpoint
    from roboseek_ms.tasks.reach import DEFAULT_ATTENTION_SPACES

    policy, meta = load_actuator(checkpoint or packaged_checkpoint(robot))
    spaces = [DEFAULT_ATTENTION_SPACES[robot]] + list(extra_spaces)
    return make_reacher(env, kind, policy, spaces)


def run_to_step(env, step_name: str, seed: int, reacher, residuals: dict | None = None) -> dict:
    """Reset with ``seed`` and run the steps before ``step_name``; returns their outcomes."""
    from roboseek_ms.execute.executor import KeypointSource, execute_task

    u = env.unwrapped
    target = u.step_by_name(step_name)
    env.reset(seed=seed)
    before = u.step_names[: u.step_names.index(target.name)]
    if not before:
        return {"steps": []}
    return execute_task(env, KeypointSource(residuals=dict(residuals or {})), reacher, steps=before)


@dataclass
class StepStart:
    """A step's start state, saved to restart its rollouts from."""

    step: object
    previous: object
    snapshot: EnvSnapshot
    keypoint_quat: torch.Tensor
    before: dict


def restore_step_start(env, step_name: str, seed: int, snapshot: EnvSnapshot, keypoint_quat: torch.Tensor) -> StepStart:
    """Another process's :class:`StepStart` in this env (built like that process's): reset with
    ``seed`` (what a reset sets outside the state, such as proxy-real's physics draw), then the
    snapshot. Re-running the earlier steps instead would not do: after a grasp the physics of two
    processes had drifted apart (PhysX's solver caches lie outside the state dict; measured: a
    state difference of 11.9 at place_banana's start)."""
    u = env.unwrapped
    step = u.step_by_name(step_name)
    i = u.step_names.index(step.name)
    env.reset(seed=seed)
    snapshot.restore(env)
    return StepStart(step, u.task_steps[i - 1] if i else None, snapshot, keypoint_quat, {"steps": []})


def prepare_step_start(env, step_name: str, seed: int, reacher, residuals: dict | None = None) -> StepStart:
    """Reset with ``seed``, run the steps before ``step_name`` and save the state."""
    from roboseek_ms.tasks.steps import step_keypoint_pose

    u = env.unwrapped
    step = u.step_by_name(step_name)  # KeyError with the valid names
    before = run_to_step(env, step.name, seed, reacher, residuals)
    previous = u.task_steps[u.step_names.index(step.name) - 1] if before["steps"] else None
    snap = EnvSnapshot(env)
    _, kp_quat = (t.cpu().float() for t in step_keypoint_pose(u, step))
    return StepStart(step, previous, snap, kp_quat, before)


def rollout_candidates(env, start: StepStart, reacher, rows: torch.Tensor, ids: list[int], qpos_noise: float,
                       seed: int) -> list[tuple[float, bool, float]]:
    """Each row [3] (a keypoint position) rolled out from ``start``: (reward, success, reach gap).
    Rollout ``ids[i]`` draws its qpos noise from its own stream, wherever it runs."""
    from roboseek_ms.execute.executor import run_step

    out = []
    for row, i in zip(rows, ids):
        g = torch.Generator().manual_seed(seed * 1_000_003 + int(i)) if qpos_noise > 0 else None
        start.snapshot.restore(env, qpos_noise, g)
        o = run_step(env, start.step, row[None].float(), start.keypoint_quat, reacher, start.previous)
        out.append((float(o.reward[0]), bool(o.success[0]), float(o.reach_gap[0])))
    return out


def step_cem(env, step_name: str, prior_noise: float, seed: int, cfg: CEMConfig, reacher,
             residuals: dict | None = None, rollout_qpos_noise: float = 0.005, progress: bool = True,
             reach_gap_weight: float = 1.0, pool=None) -> dict:
    """CEM on ``step_name`` (module docstring). ``pool``: a :class:`roboseek_ms.cem.pool.RolloutPool`
    of workers built like ``env`` and ``reacher`` to share each iteration's rollouts with.
    Returns the report (without the history)."""
    from roboseek_ms.cem.pool import state_fingerprint
    from roboseek_ms.tasks.steps import step_keypoint_pose

    u = env.unwrapped
    step = u.step_by_name(step_name)  # KeyError with the valid names
    if step.gripper != "open_then_close":
        reach_gap_weight = 0.0  # see the module docstring, 3.
    t0 = time.time()
    start = prepare_step_start(env, step.name, seed, reacher, residuals)
    prev_ok = all(all(o.success) for o in start.before["steps"])
    parallel = pool is not None and pool.workers > 0
    if parallel:
        pool.prepare(step.name, seed, start.snapshot, start.keypoint_quat, state_fingerprint(env))
    kp_pos, kp_quat = (t.cpu().float() for t in step_keypoint_pose(u, step))
    mu0 = step_prior(u, step, prior_noise, seed)
    sigma0 = max(prior_noise, 0.01)
    space0 = GaussianSpace(mu0, torch.eye(3, dtype=torch.float64) * sigma0 ** 2)
    noise = rollout_qpos_noise if cfg.n > 1 else 0.0
    rollouts = {"n": 0}

    def rollout(batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        ids = list(range(rollouts["n"], rollouts["n"] + len(batch)))
        rollouts["n"] += len(batch)

        def local(rows, ids_):
            return rollout_candidates(env, start, reacher, rows, ids_, noise, seed)

        res = pool.map(local, batch, ids, noise, seed) if parallel else local(batch, ids)
        r, s, gap = zip(*res)
        return torch.tensor(r), torch.tensor(s), torch.tensor(gap)

    def evaluate(batch):
        r, _, gap = rollout(batch)
        return r - reach_gap_weight * gap

    res = cross_entropy_method(evaluate, space0, cfg, progress=progress)
    final = res.space.mean
    # judged: the prior's mean, CEM's, and the step's own keypoint (residual 0: what an executor
    # that trusts perception does), n rollouts each
    n = cfg.n
    judge = torch.stack([mu0.float()] * n + [final.float()] * n + [kp_pos[0].float()] * n)
    r, s, gap = rollout(judge)
    r0, r1, rk = r[:n], r[n:2 * n], r[2 * n:]
    s0, s1, sk = s[:n], s[n:2 * n], s[2 * n:]
    g0, g1, gk = gap[:n], gap[n:2 * n], gap[2 * n:]
    rot = quat_to_matrix_np(kp_quat[0].numpy())
    residual = rot.T @ (final.numpy() - kp_pos[0].double().numpy())
    return {
        "command": "cem",
        "step": step.name,
        "keypoint": f"{step.object}/{step.keypoint}",
        "seed": seed,
        "prior_noise_m": prior_noise,
        "previous_steps_succeeded": prev_ok,
        "reward_prior": float(r0.mean()),
        "reward_final": float(r1.mean()),
        "reward_keypoint": float(rk.mean()),
        "reach_gap_prior_m": float(g0.mean()),
        "reach_gap_final_m": float(g1.mean()),
        "reach_gap_keypoint_m": float(gk.mean()),
        "reach_gap_weight": reach_gap_weight,
        "return_prior": float((r0 - reach_gap_weight * g0).mean()),
        "return_final": float((r1 - reach_gap_weight * g1).mean()),
        "return_keypoint": float((rk - reach_gap_weight * gk).mean()),
        "success_prior": float(s0.float().mean()),
        "success_final": float(s1.float().mean()),
        "success_keypoint": float(sk.float().mean()),
        "keypoint_error_prior_m": float(torch.linalg.norm(mu0 - kp_pos[0].double())),
        "keypoint_error_final_m": float(torch.linalg.norm(final - kp_pos[0].double())),
        "keypoint_true": kp_pos[0].tolist(),
        "mean_prior": mu0.tolist(),
        "mean_final": final.tolist(),
        "residual_in_keypoint_frame": residual.tolist(),
        "iterations": res.iterations,
        "rollouts": rollouts["n"],
        "stopped_by": res.stopped_by,
        "wall_time_s": time.time() - t0,
        "_result": res,
    }


def step_prior(env, step, prior_noise: float, seed: int) -> torch.Tensor:
    """The noisy oracle's 3-D proposal of ``step``'s keypoint where the env is now, [3] float64;
    each step of a task draws its own noise (stream ``seed * 1000 + step index``)."""
    from roboseek_ms.perception.priors import NoisyOracle
    from roboseek_ms.tasks.steps import step_keypoint_pose

    u = env.unwrapped
    p, q = step_keypoint_pose(u, step)
    oracle = NoisyOracle({step.keypoint: (p[0].cpu().numpy(), q[0].cpu().numpy())}, noise_3d=prior_noise,
                         wrong_part_prob=0.0, seed=seed * 1000 + u.step_names.index(step.name))
    return torch.as_tensor(np.asarray(oracle.propose(None, [step.keypoint])[0].point, dtype=float))


def quat_to_matrix_np(q) -> np.ndarray:
    from roboseek_ms.utils.geometry import quat_to_matrix

    return quat_to_matrix(torch.as_tensor(q, dtype=torch.float64)).numpy()


def run_cem_cmd(cfg: CemCmd) -> dict:
    from roboseek_ms.eval.video import check_env_id

    check_env_id(cfg.env)
    if cfg.report is not None and Path(cfg.report).suffix != ".json":
        raise ValueError(f"--report must name a .json file, got {str(cfg.report)!r}")
    env = make_task_env(cfg.env, cfg.robot, cfg.world, cfg.packages_dir)
    try:
        u = env.unwrapped
        if not hasattr(u, "task_steps") or not u.task_steps:
            raise ValueError(f"--env {cfg.env} has no task steps to refine")
        u.step_by_name(cfg.step)
        extra = []
        ckpt = cfg.checkpoint
        if cfg.finetune_steps and cfg.reacher != "ik":
            from roboseek_ms.rl.finetune import finetune_around_step

            ft = finetune_around_step(env, cfg.step, cfg.robot, cfg.prior_noise, cfg.seed, cfg.finetune_steps,
                                      checkpoint=ckpt, progress=cfg.progress)
            ckpt, extra = ft["checkpoint"], [ft["space"]]
        reacher = load_reacher(env, cfg.reacher, cfg.robot, ckpt, extra)
        ccfg = cfg.cem_config()
        from roboseek_ms.cem.pool import EnvSpec, RolloutPool, auto_workers

        spec = EnvSpec(cfg.env, cfg.robot, cfg.world, cfg.packages_dir, cfg.reacher, ckpt, extra)
        with RolloutPool(spec, auto_workers(cfg.rollout_workers, cfg.m * cfg.n)) as pool:
            rep = step_cem(env, cfg.step, cfg.prior_noise, cfg.seed, ccfg, reacher,
                           rollout_qpos_noise=cfg.rollout_qpos_noise, progress=cfg.progress,
                           reach_gap_weight=cfg.reach_gap_weight, pool=pool)
            rep["rollout_workers"] = pool.workers
    finally:
        env.close()
    res = rep.pop("_result")
    rep.update({"env": cfg.env, "robot": cfg.robot, "world": cfg.world, "reacher": cfg.reacher,
                "cem_config": ccfg.as_dict(),
                "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}})
    if cfg.report is not None:
        base = Path(cfg.report).with_suffix("")
        rep["history"] = str(save_history(res, base.with_name(base.name + ".history.json")))
        rep["history_plot"] = str(plot_history(res, base.with_name(base.name + ".history.png")))
        save_atomic(rep, Path(cfg.report))
    return rep


def summary(rep: dict) -> str:
    return (f"{rep['step']} (seed {rep['seed']}, prior noise {100 * rep['prior_noise_m']:.1f} cm): reward "
            f"{rep['reward_prior']:.3f} -> {rep['reward_final']:.3f}, success {rep['success_prior']:.0%} -> "
            f"{rep['success_final']:.0%}, keypoint error {1000 * rep['keypoint_error_prior_m']:.1f} -> "
            f"{1000 * rep['keypoint_error_final_m']:.1f} mm; {rep['iterations']} iterations, "
            f"{rep['rollouts']} rollouts, {rep['wall_time_s']:.0f} s")
