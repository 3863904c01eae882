"""Per-step actuator training (loop/actuator_steps.py), the twin's start pools and latency, and the
actuator driving a roboseek trial."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from roboseek_ms.loop.actuator_steps import (StepTrainConfig, pool_success, step_spaces, train_step_actuator,
                                            variant_config)
from roboseek_ms.policy.checkpoint import load_actuator, packaged_checkpoint
from roboseek_ms.rl.ppo import PPO, PPOConfig
from roboseek_ms.tasks.reach_twin import KinematicReachEnv, StartPool, TwinRandomization

DATA = Path(__file__).parent / "data" / "drawer_placing_grasp_handle_pool.json"


def _pool_rows(part: str) -> dict:
    d = json.loads(DATA.read_text())[part]
    return {k: torch.tensor(v) for k, v in d.items()}


def test_twin_latency_delays_the_command():
    fixed = TwinRandomization(beta_scale=(1.0, 1.0), rho_delta=(0.0, 0.0), init_qvel_std=0.0, latency=(2, 2))
    env = KinematicReachEnv("piper", 2, randomization=fixed, robot_init_qpos_noise=0.0, seed=0)
    env.reset(seed=0)
    q0 = env.q.clone()
    a = torch.zeros(2, env.action_dim)
    a[:, 0] = 1.0
    env.step(a)
    assert torch.equal(env.q, q0)  # the command is in flight
    env.step(torch.zeros(2, env.action_dim))
    assert torch.equal(env.q, q0)
    env.step(torch.zeros(2, env.action_dim))  # applied now, two steps late
    assert torch.allclose(env.q[:, 0] - q0[:, 0], env.delta[0] * env.beta0[0])
    assert torch.equal(env.q[:, 1:], q0[:, 1:])
    with pytest.raises(ValueError, match="latency"):
        TwinRandomization(latency=(2, 1))


def test_start_pool_episodes_start_where_recorded():
    rows = _pool_rows("train")
    jitter = (0.01, 0.02, 0.03)
    pool = StartPool(rows["qpos"][:5], rows["key_pos"][:5], rows["key_quat"][:5], jitter, 0.0, 0.0)
    env = KinematicReachEnv("kinova_gen3", 64, randomization=None, robot_init_qpos_noise=0.0, start_pool=pool, seed=1)
    env.reset(seed=1)
    # every episode starts at one of the rows, its target that row's waypoint moved within the jitter
    d = (env.q[:, None] - pool.qpos[None]).abs().amax(-1)  # [64, 5]
    row = d.argmin(1)
    assert d.min(1).values.max() < 1e-6
    off = (env.key_pos - pool.key_pos[row]).abs()
    assert (off <= torch.tensor(jitter) + 1e-6).all()
    assert (off[:, 2] > 0.02).any()  # and the jitter is used
    assert torch.allclose(env.key_quat.abs(), pool.key_quat[row].abs(), atol=1e-5)  # no cone, no twist
    with pytest.raises(ValueError, match="key_pos"):
        StartPool(rows["qpos"][:5], rows["key_pos"][:4], rows["key_quat"][:5])


def test_step_spaces_hold_the_recorded_waypoints():
    rows = _pool_rows("train")
    spaces = step_spaces(rows, (0.02, 0.02, 0.02), 0.1)
    inside = torch.stack([s.contains(rows["key_pos"], rows["key_quat"]) for s in spaces]).any(0)
    assert inside.float().mean() > 0.95
    far = rows["key_pos"] + torch.tensor([0.0, 0.0, 0.5])
    assert not torch.stack([s.contains(far, rows["key_quat"]) for s in spaces]).any()


def test_step_training_improves_heldout_success(tmp_path):
    """The packaged Gen3 actuator (trained on top-down keypoints) reaches none of the handle
    grasp's recorded waypoints; 16k twin steps of DAgger in that space lift it (measured: 0 -> 20 %
    at 1 cm, median error 88 -> 17 mm, 18 s; with the expert's goal solved once per episode: at
    this budget re-solving it every step, the default, gave 3 %)."""
    torch.manual_seed(0)
    cfg = StepTrainConfig(dagger_steps=16_384, ppo_steps=2_048, ppo_num_steps=16, ppo_value_warmup=1,
                          eval_episodes=64, seed=0, threads=1, dagger_replan_every=0)
    out = tmp_path / "grasp_handle.pt"
    rep = train_step_actuator("kinova_gen3", "grasp_handle", _pool_rows("train"), _pool_rows("heldout"),
                              packaged_checkpoint("kinova_gen3"), out, cfg)
    assert rep["before"]["median_error_m"] > 0.05
    assert rep["after_dagger"]["median_error_m"] < 0.6 * rep["before"]["median_error_m"]
    assert rep["after_dagger"]["success_rate"] > rep["before"]["success_rate"] + 0.05
    # PPO ran (and moved the actor), and is kept only where it does not lower held-out success
    assert rep["ppo_actor_iterations"] >= 1 and rep["ppo_last"]["minibatches"] >= 1
    assert rep["final"]["success_rate"] >= rep["after_dagger"]["success_rate"]
    policy, meta = load_actuator(out, robot="kinova_gen3")
    again = pool_success(policy, "kinova_gen3", StartPool(**_pool_rows("heldout"), pos_jitter=cfg.pos_jitter,
                                                           cone=cfg.cone, twist=cfg.twist), cfg)
    assert again["success_rate"] == pytest.approx(rep["final"]["success_rate"])
    assert meta["attention_spaces"] and meta["attention_spaces"][0]["center_quat"] != [0.0, 1.0, 0.0, 0.0]


def test_value_loss_leaves_the_shared_trunk_alone_when_told():
    """value_trunk_grad=False: with zero advantages (no policy gradient) an update changes the
    critic head only; with it on, the trunk moves too."""
    policy, _ = load_actuator(packaged_checkpoint("piper"), robot="piper")
    n = policy.cfg.num_joints
    shapes = {"joint_sin": (n,), "joint_cos": (n,), "joint_pos": (n,), "prev_action": (n,), "keypoint_pose": (7,),
              "tcp_pose": (7,)}
    moved = {}
    for flag in (False, True):
        p = load_actuator(packaged_checkpoint("piper"), robot="piper")[0]
        ppo = PPO(p, PPOConfig(num_steps=4, num_minibatches=1, num_epochs=1, normalize_advantages=False,
                               critic_lr=1e-2, value_trunk_grad=flag, target_kl=None), 8, shapes, n)
        g = torch.Generator().manual_seed(0)
        for _ in range(4):
            inputs = {k: torch.randn(8, *s, generator=g) for k, s in shapes.items()}
            for key in ("keypoint_pose", "tcp_pose"):
                inputs[key][:, 3:] = torch.nn.functional.normalize(inputs[key][:, 3:], dim=-1)
            ppo.act(inputs)
            ppo.process_env_step(torch.randn(8, generator=g), torch.zeros(8, dtype=torch.bool),
                                 torch.zeros(8, dtype=torch.bool))
        ppo.compute_returns(torch.zeros(8))
        ppo.storage.advantages.zero_()
        before = {k: v.clone() for k, v in p.state_dict().items()}
        ppo.update()
        after = p.state_dict()
        moved[flag] = {k for k in before if not torch.equal(before[k], after[k])}
    assert moved[False] and all(k.startswith("critic") for k in moved[False])
    assert any(k.startswith("trunk") for k in moved[True])


def test_ablation_variants_really_differ(tmp_path):
    """`w/o DR`: no latency or dynamics draws on the twin and no input noise; `w/o TE`: the actuator
    reads raw joint angles (its joint encoder's first layer takes 2 features, not 3)."""
    rows, held = _pool_rows("train"), _pool_rows("heldout")
    tiny = dict(dagger_steps=256, ppo_steps=0, num_envs=16, eval_episodes=8, eval_steps=5, threads=1)
    reps = {}
    for name in ("full", "no-dr", "no-te"):
        cfg = variant_config(name, **tiny)
        reps[name] = train_step_actuator("kinova_gen3", "grasp_handle", rows, held, packaged_checkpoint("kinova_gen3"),
                                         tmp_path / f"{name}.pt", cfg)
    full, _ = load_actuator(tmp_path / "full.pt", robot="kinova_gen3")
    no_dr, _ = load_actuator(tmp_path / "no-dr.pt", robot="kinova_gen3")
    no_te, _ = load_actuator(tmp_path / "no-te.pt", robot="kinova_gen3")
    assert full.cfg.obs_noise_std > 0 and no_dr.cfg.obs_noise_std == 0
    assert full.cfg.joint_encoding == "trig" and no_te.cfg.joint_encoding == "raw"
    assert no_te.joint_encoder[0].in_features == 2 and full.joint_encoder[0].in_features == 3
    # the raw-angle actuator's output depends on the angle itself, not on its sine and cosine
    n = full.cfg.num_joints
    q = torch.zeros(1, n)
    inputs = {"joint_sin": q.sin(), "joint_cos": q.cos(), "joint_pos": q, "prev_action": torch.zeros(1, n),
              "keypoint_pose": torch.tensor([[0.5, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0]]),
              "tcp_pose": torch.tensor([[0.4, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0]])}
    turned = dict(inputs, joint_pos=q + 2 * torch.pi)  # the same angles, a turn apart
    with torch.no_grad():
        assert torch.allclose(full(inputs)[0], full(turned)[0])
        assert not torch.allclose(no_te(inputs)[0], no_te(turned)[0])
    # the twins the variants train on: randomised (latency 0-3) or not
    pool = StartPool(**rows)
    dr = KinematicReachEnv("kinova_gen3", 256, randomization=TwinRandomization(latency=(0, 3)), start_pool=pool, seed=0)
    plain = KinematicReachEnv("kinova_gen3", 256, randomization=None, start_pool=pool, seed=0)
    dr.reset(seed=0)
    plain.reset(seed=0)
    assert set(dr.latency.tolist()) == {0, 1, 2, 3} and set(plain.latency.tolist()) == {0}
    assert dr.beta.std(0).min() > 0 and torch.equal(plain.beta, plain.beta0.expand_as(plain.beta))


@pytest.mark.slow
def test_the_actuator_drives_every_control_step_of_a_roboseek_step(tmp_path):
    """From the step's record: with the actuator reacher (a per-step checkpoint for grasp_handle)
    every control step of the step, its transition and free-space moves included, is the
    actuator's; with IK none is."""
    import gymnasium as gym

    from roboseek_ms.execute.episode import execute_task
    from roboseek_ms.execute.reachers import StepwiseReacher, load_reacher
    from roboseek_ms.execute.robot import robot_view
    from roboseek_ms.loop.refine_task import nominal_source, sim_pointer

    ck = tmp_path / "grasp_handle.pt"
    train_step_actuator("kinova_gen3", "grasp_handle", _pool_rows("train"), _pool_rows("heldout"),
                        packaged_checkpoint("kinova_gen3"), ck,
                        StepTrainConfig(dagger_steps=256, ppo_steps=0, num_envs=16, eval_episodes=4, eval_steps=2,
                                        threads=1))
    env = gym.make("RoboSeek-DrawerPlacing-v1", world="library", robot_uids="kinova_gen3")
    try:
        fractions = {}
        for kind in ("actuator", "ik"):
            env.reset(seed=3)
            robot = robot_view(env, 3)
            reacher = load_reacher(robot.facts, kind, step_checkpoints={"grasp_handle": ck} if kind != "ik" else None)
            assert isinstance(reacher, StepwiseReacher) == (kind == "actuator")
            source = nominal_source(env, sim_pointer(env, 0.0))
            out = execute_task(robot, env.unwrapped.task_steps[:1], source, reacher)
            o = out["steps"][0]
            assert sum(o.steps) > 0
            fractions[kind] = o.actuator_fraction
            if kind == "actuator":
                assert reacher.current is reacher.per_step["grasp_handle"]
        assert fractions == {"actuator": 1.0, "ik": 0.0}
    finally:
        env.close()


def test_attention_file_actuators_are_checked(tmp_path):
    from roboseek_ms.keypoints.attention_file import read_attention_actuators

    (tmp_path / "a.pt").write_bytes(b"x")
    f = tmp_path / "attention.json"
    f.write_text(json.dumps({"steps": {}, "actuators": {"grasp_handle": "a.pt"}}))
    assert read_attention_actuators(f) == {"grasp_handle": str(tmp_path / "a.pt")}
    f.write_text(json.dumps({"steps": {}, "actuators": {"grasp_handle": "missing.pt"}}))
    with pytest.raises(FileNotFoundError, match=r"attention.json: field 'actuators.grasp_handle' names .*missing.pt"):
        read_attention_actuators(f)
    f.write_text(json.dumps({"steps": {}, "actuators": ["a.pt"]}))
    with pytest.raises(ValueError, match="field 'actuators' must map step names"):
        read_attention_actuators(f)
    assert read_attention_actuators(None) == {}


def test_actuator_variants_reach_the_pipeline_and_the_attention_file(tmp_path):
    from roboseek_ms.eval.pipeline import PipelineCmd
    from roboseek_ms.keypoints.attention_file import read_attention_variant

    assert variant_config("no-dr", dagger_steps=8).domain_randomization is False
    assert variant_config("no-te").joint_encoding == "raw" and variant_config("full") == StepTrainConfig()
    with pytest.raises(ValueError, match="actuator variant 'wo-dr'"):
        variant_config("wo-dr")
    with pytest.raises(ValueError, match="--actuator-variant: unknown variant 'raw'"):
        PipelineCmd(reacher="actuator", actuator_variant="raw")
    with pytest.raises(ValueError, match="--actuator-variant no-dr: .* needs --reacher actuator"):
        PipelineCmd(reacher="ik", actuator_variant="no-dr")
    with pytest.raises(ValueError, match="--no-finetune"):
        PipelineCmd(reacher="actuator", actuator_variant="no-te", no_finetune=True)
    f = tmp_path / "attention.json"
    f.write_text(json.dumps({"steps": {}, "actuators": {"grasp_handle": "a.pt"}, "actuator_variant": "no-te"}))
    assert read_attention_variant(f) == "no-te"
    f.write_text(json.dumps({"steps": {}, "actuators": {"grasp_handle": "a.pt"}}))
    assert read_attention_variant(f) == "full"  # written before the field: the full recipe
    f.write_text(json.dumps({"steps": {}}))
    assert read_attention_variant(f) is None
    f.write_text(json.dumps({"steps": {}, "actuators": {}, "actuator_variant": "wo-te"}))
    with pytest.raises(ValueError, match="attention.json: field 'actuator_variant'"):
        read_attention_variant(f)


@pytest.mark.slow
def test_pipeline_trains_an_actuator_per_step(tmp_path):
    """The pipeline's stage 3a on a scene (the library world here, for speed; the pipeline hands it
    the sim world of its reconstruction): a checkpoint and a before/after report per step."""
    import gymnasium as gym

    from roboseek_ms.eval.pipeline import PipelineCmd, finetune_actuators

    cfg = PipelineCmd(reacher="actuator", finetune_steps=256, finetune_ppo_steps=0, finetune_episodes=2,
                      finetune_eval_episodes=4, out=tmp_path, progress=False)
    env = gym.make("RoboSeek-DrawerPlacing-v1", world="library", robot_uids="kinova_gen3")
    try:
        report = {"stages": {}}
        cks = finetune_actuators(cfg, env, report)
    finally:
        env.close()
    steps = ["grasp_handle", "open_drawer", "grasp_banana", "place_banana", "close_drawer"]
    assert sorted(cks) == sorted(steps)
    for s in steps:
        assert Path(cks[s]).is_file()
        rep = json.loads((tmp_path / "actuators" / f"{s}.json").read_text())
        assert rep["train_rows"] > 0 and rep["heldout_rows"] > 0
        assert set(report["stages"]["finetune"]["per_step"][s]) >= {"before", "final", "seconds"}
    skipped = {"stages": {}}
    assert finetune_actuators(PipelineCmd(reacher="ik", out=tmp_path), None, skipped) == {}
    assert skipped["stages"]["finetune"]["skipped"] is True


def _through_table(uid, qpos, chain):
    links = chain.forward(qpos.double(), all_links=True)
    z = torch.stack([t[:, 2, 3] for name, t in links.items() if name != chain.root], -1)
    return (z < -0.005).any(-1)


def test_the_clear_expert_keeps_the_arm_out_of_the_table():
    """The twin has no table. The plain IK expert's joint-space path from the rest pose to the
    handle's side grasp runs links under the table top (an actuator copying it dragged the hand
    along the table in physics, 34 % of these episodes); the clear expert's goals, the scripted
    reacher's, almost never do (3 %: its check samples the straight joint-space line, which the
    clamped joint steps leave), not counting goal poses that themselves have a link under the table
    top (a target jittered 2 cm lower)."""
    from roboseek_ms.agents.model import robot_model
    from roboseek_ms.rl.imitation import ObsIKExpert

    rows = _pool_rows("train")
    first = torch.ones(len(rows["qpos"]), dtype=torch.bool)
    first[1:] = (rows["key_pos"][1:] - rows["key_pos"][:-1]).abs().amax(-1) > 1e-6
    pool = StartPool(rows["qpos"][first], rows["key_pos"][first], rows["key_quat"][first], cone=0.1, twist=0.1)
    chain = robot_model("kinova_gen3").chain
    n, out = 32, {}
    for clear in (False, True):
        env = KinematicReachEnv("kinova_gen3", n, randomization=None, seed=3, start_pool=pool, max_episode_steps=61,
                                terminate_on_success=False)
        obs, _ = env.reset(seed=3)
        expert = ObsIKExpert("kinova_gen3", n, gain=0.5, clear=clear)
        ok, through = torch.zeros(n, dtype=torch.bool), torch.zeros(n, dtype=torch.bool)
        for _ in range(60):
            expert.replan(obs, torch.arange(n))
            obs, _, _, _, info = env.step(torch.cat([expert.action(obs), torch.ones(n, 1)], -1))
            ok |= info["success"]
            through |= _through_table("kinova_gen3", env.q[:, :7], chain)
        goal_under = _through_table("kinova_gen3", expert.q_goal, chain)
        out[clear] = (float(ok.float().mean()), float((through & ~goal_under).float().mean()))
    assert out[False][1] > 0.15, out  # the plain expert does go through the table on the way
    assert out[True][1] <= min(0.05, out[False][1] / 4) and out[True][0] >= 0.95, out
