"""The actuator and its trainer: GAE by hand, PPO learning, the transformer's wiring, resume."""

import shutil

import pytest
import torch

from roboseek_ms.policy import ActorCritic, ActuatorConfig
from roboseek_ms.rl.curriculum import EARLY, LATE, RewardCurriculum
from roboseek_ms.rl.gae import compute_gae
from roboseek_ms.rl.ppo import PPO, PPOConfig
from roboseek_ms.rl.runner import OnPolicyRunner, RunnerConfig
from roboseek_ms.tasks.reach_twin import KinematicReachEnv


def col(*v):
    return torch.tensor(v, dtype=torch.float32)[:, None]


def test_gae_by_hand_without_episode_ends():
    r, v, nv = col(1, 2, 3), col(0.5, 1.0, 1.5), col(1.0, 1.5, 2.0)
    z = torch.zeros(3, 1, dtype=torch.bool)
    adv, ret = compute_gae(r, v, nv, z, z, gamma=0.9, lam=0.8)
    # delta = (1.4, 2.35, 3.3); A2 = 3.3, A1 = 2.35 + 0.72 * 3.3, A0 = 1.4 + 0.72 * A1
    assert adv[:, 0].tolist() == pytest.approx([4.80272, 4.726, 3.3], abs=1e-5)
    assert ret[:, 0].tolist() == pytest.approx([5.30272, 5.726, 4.8], abs=1e-5)


def test_gae_termination_cuts_the_bootstrap_and_the_trace():
    r, v, nv = col(1, 2, 3), col(0.5, 1.0, 1.5), col(1.0, 1.5, 2.0)
    term = torch.tensor([[False], [True], [False]])
    adv, _ = compute_gae(r, v, nv, term, torch.zeros_like(term), gamma=0.9, lam=0.8)
    # delta1 = 2 - 1.0 (no bootstrap), A1 = 1.0; A0 = 1.4 + 0.72 * 1.0; A2 = 3.3 (next episode)
    assert adv[:, 0].tolist() == pytest.approx([2.12, 1.0, 3.3], abs=1e-5)


def test_gae_truncation_bootstraps_from_the_final_observation():
    r, v = col(1, 2, 3), col(0.5, 1.0, 1.5)
    nv = col(1.0, 5.0, 2.0)  # V(final observation) = 5.0 after the truncated step 1
    trunc = torch.tensor([[False], [True], [False]])
    adv, _ = compute_gae(r, v, nv, torch.zeros_like(trunc), trunc, gamma=0.9, lam=0.8)
    # delta1 = 2 + 0.9 * 5 - 1 = 5.5, trace cut after it; A0 = 1.4 + 0.72 * 5.5
    assert adv[:, 0].tolist() == pytest.approx([5.36, 5.5, 3.3], abs=1e-5)


def test_ppo_uses_final_values_only_after_truncation():
    policy = ActorCritic(ActuatorConfig(2, arch="mlp", mlp_hidden=(8, 8), head_hidden=(8,)))
    shapes = {"joint_sin": (2,), "joint_cos": (2,), "joint_pos": (2,), "prev_action": (2,), "keypoint_pose": (7,)}
    ppo = PPO(policy, PPOConfig(num_steps=3, gamma=0.9, lam=0.8, num_minibatches=1), 1, shapes, 2)
    inputs = {k: torch.zeros(1, *s) for k, s in shapes.items()}
    values = [0.5, 1.0, 1.5]
    for t, (rew, trunc) in enumerate([(1.0, False), (2.0, True), (3.0, False)]):
        ppo._pending = (inputs, torch.zeros(1, 2), torch.zeros(1), torch.tensor([values[t]]))
        ppo.process_env_step(torch.tensor([rew]), torch.tensor([False]), torch.tensor([trunc]),
                             torch.tensor([5.0]) if trunc else None)
    ppo.compute_returns(last_values=torch.tensor([2.0]))
    assert ppo.storage.advantages[:, 0].tolist() == pytest.approx([5.36, 5.5, 3.3], abs=1e-5)


def _inputs(b, n, g=None):
    g = g or torch.Generator().manual_seed(0)
    q = torch.randn(b, n, generator=g)
    quat = torch.nn.functional.normalize(torch.randn(b, 4, generator=g), dim=-1)
    return {"joint_sin": q.sin(), "joint_cos": q.cos(), "joint_pos": q,
            "prev_action": torch.randn(b, n, generator=g) * 0.1,
            "keypoint_pose": torch.cat([torch.randn(b, 3, generator=g) * 0.2, quat], -1)}


def test_transformer_shapes_token_order_and_heads_on_the_keypoint_token():
    cfg = ActuatorConfig(num_joints=7)
    assert (cfg.num_layers, cfg.num_heads) == (6, 3)
    torch.manual_seed(0)
    m = ActorCritic(cfg).eval()
    x = _inputs(5, 7)
    enc = m.encode(x)
    assert enc.shape == (5, 8, cfg.embed_dim)
    mean, value = m.heads(enc)
    assert mean.shape == (5, 7) and value.shape == (5,)
    # the heads read token 0 only
    noisy = enc.clone()
    noisy[:, 1:] += torch.randn_like(noisy[:, 1:])
    m2, v2 = m.heads(noisy)
    assert torch.allclose(m2, mean) and torch.allclose(v2, value)
    noisy = enc.clone()
    noisy[:, 0] += 1.0
    m3, v3 = m.heads(noisy)
    assert not torch.allclose(m3, mean) and not torch.allclose(v3, value)
    # token 0 is the keypoint's, then one token per joint in joint order
    seen = {}
    m.trunk.register_forward_hook(lambda mod, inp, out: seen.setdefault("tokens", inp[0]))
    m.encode(x)
    from roboseek_ms.policy.actor_critic import keypoint_features

    key_tok = m.keypoint_encoder(keypoint_features(x["keypoint_pose"])) + m.token_embedding[0]
    joint_tok = m.joint_encoder(m.joint_features(x)) + m.token_embedding[1:]
    assert torch.allclose(seen["tokens"][:, 0], key_tok, atol=1e-6)
    assert torch.allclose(seen["tokens"][:, 1:], joint_tok, atol=1e-6)
    assert m.joint_features(x).shape == (5, 7, 3)
    # joints are told apart: swapping two joints' features changes the action
    sw = {k: v.clone() for k, v in x.items()}
    for k in ("joint_sin", "joint_cos", "prev_action"):
        sw[k][:, [0, 1]] = sw[k][:, [1, 0]]
    assert not torch.allclose(m(sw)[0], mean)


def test_relative_keypoint_features_are_zero_on_target_and_warm_start_keeps_behaviour(tmp_path):
    import dataclasses

    from roboseek_ms.policy.actor_critic import relative_keypoint_features
    from roboseek_ms.policy.checkpoint import load_weights

    x = _inputs(6, 7)
    tcp = x["keypoint_pose"].clone()
    assert relative_keypoint_features(x["keypoint_pose"], tcp).abs().max() < 1e-5
    # 1 cm along the TCP's own x axis reads as +0.1 in the first feature, whatever the frame
    from roboseek_ms.utils.geometry import quat_to_matrix

    shifted = x["keypoint_pose"].clone()
    shifted[:, :3] += 0.01 * quat_to_matrix(tcp[:, 3:7])[..., :, 0]
    f = relative_keypoint_features(shifted, tcp)
    assert torch.allclose(f[:, :3], torch.tensor([0.1, 0.0, 0.0]).expand(6, 3), atol=1e-5)
    assert relative_keypoint_features(shifted + torch.tensor([5.0, 0, 0, 0, 0, 0, 0]), tcp)[:, 0].max() <= 1.0

    torch.manual_seed(0)
    base = ActorCritic(ActuatorConfig(num_joints=7)).eval()
    rel = ActorCritic(dataclasses.replace(base.cfg, relative_keypoint=True)).eval()
    load_weights(rel, base.state_dict(), "base")  # only the new encoder is missing: allowed
    y = dict(x, tcp_pose=shifted)
    assert torch.allclose(rel(y)[0], base(x)[0]), "a warm start must keep the checkpoint's behaviour"
    with pytest.raises(KeyError, match="tcp_pose"):
        rel(x)
    # once its encoder has weights, the actor reads the TCP pose
    with torch.no_grad():
        rel.relative_encoder[-1].weight.normal_()
    assert not torch.allclose(rel(y)[0], rel(dict(x, tcp_pose=tcp))[0])
    # anything else that does not fit is an error naming the source
    with pytest.raises(ValueError, match="weights do not fit"):
        load_weights(base, rel.state_dict(), "rel.pt")
    mlp = ActorCritic(ActuatorConfig(7, arch="mlp", relative_keypoint=True))
    assert mlp(y)[0].shape == (6, 7)


def test_ablations_raw_angles_and_mlp():
    raw = ActorCritic(ActuatorConfig(6, joint_encoding="raw")).eval()
    x = _inputs(4, 6)
    a = raw(x)[0]
    y = dict(x, joint_sin=torch.zeros(4, 6), joint_cos=torch.zeros(4, 6))
    assert torch.allclose(raw(y)[0], a), "raw encoding must not read sin/cos"
    y = dict(x, joint_pos=x["joint_pos"] + 0.5)
    assert not torch.allclose(raw(y)[0], a)
    mlp = ActorCritic(ActuatorConfig(6, arch="mlp"))
    tf = ActorCritic(ActuatorConfig(6))
    assert mlp(x)[0].shape == (4, 6)
    n_mlp = sum(p.numel() for p in mlp.parameters())
    n_tf = sum(p.numel() for p in tf.parameters())
    assert 0.3 < n_mlp / n_tf < 6, (n_mlp, n_tf)
    with pytest.raises(ValueError, match="arch"):
        ActuatorConfig(6, arch="rnn")


def test_curriculum_moves_the_weights():
    c = RewardCurriculum()
    assert c.weights_at(0.0) == EARLY and c.weights_at(1.0) == LATE
    mid = c.weights_at(0.25)
    assert EARLY.w_ori < mid.w_ori < LATE.w_ori
    with pytest.raises(ValueError):
        RewardCurriculum(((0.5, EARLY),))


def _runner(log_dir, total_iters, num_envs=64, seed=0, arch="mlp", half=(0.03, 0.03, 0.02)):
    # reach and hold: episodes run to the time limit (see TrainConfig.terminate_on_success)
    env = KinematicReachEnv("piper", num_envs, attention_space={"half_extents": half, "cone_half_angle": 0.1},
                            seed=seed, terminate_on_success=False)
    cfg = ActuatorConfig(6, arch=arch, mlp_hidden=(128, 128), head_hidden=(64,), embed_dim=24, ff_dim=48,
                         obs_noise_std=0.001)
    ppo = PPOConfig(num_steps=16, num_minibatches=2, num_epochs=4, lr=1e-3)
    return OnPolicyRunner(env, cfg, ppo, RewardCurriculum(),
                          RunnerConfig(total_steps=total_iters * 16 * num_envs, log_dir=str(log_dir), seed=seed,
                                       save_every=1, progress=False))


def _success(runner, episodes=64):
    """Deterministic success rate of the runner's policy on a fresh twin."""
    from roboseek_ms.policy.actor_critic import actuator_inputs

    space = runner.env.attention_space
    env = KinematicReachEnv("piper", episodes, attention_space=space, randomization=None, seed=123)
    obs, _ = env.reset(seed=123)
    ok = torch.zeros(episodes, dtype=torch.bool)
    for _ in range(100):
        a = runner.policy.act(actuator_inputs(obs, 6), deterministic=True)[0]
        obs, _, term, trunc, info = env.step(torch.cat([a, torch.ones(episodes, 1)], -1))
        if "final_info" in info:
            ok |= info["_final_info"] & info["final_info"]["success"]
    return float(ok.float().mean())


def _final_distance(runner, episodes=64):
    """Median TCP-keypoint distance after 40 deterministic steps on a fresh twin."""
    from roboseek_ms.policy.actor_critic import actuator_inputs

    env = KinematicReachEnv("piper", episodes, attention_space=runner.env.attention_space, randomization=None,
                            seed=123, terminate_on_success=False)
    obs, info = env.reset(seed=123)
    for _ in range(40):
        a = runner.policy.act(actuator_inputs(obs, 6), deterministic=True)[0]
        obs, _, _, _, info = env.step(torch.cat([a, torch.ones(episodes, 1)], -1))
    return float(info["position_error"].median())


class ToyJointReach:
    """A tiny batched env with the Reach contract: 3 joints must move to target angles given as
    the keypoint's position; q += 0.1 a per step; 20-step episodes (truncation only)."""

    def __init__(self, num_envs, seed=0):
        self.num_envs, self.n, self.g = num_envs, 3, torch.Generator().manual_seed(seed)
        self.q = torch.zeros(num_envs, 3)
        self.target = torch.zeros(num_envs, 3)
        self.t = torch.zeros(num_envs, dtype=torch.long)
        self.a = torch.zeros(num_envs, 4)

    def _reset(self, idx):
        self.q[idx] = (torch.rand(len(idx), 3, generator=self.g) - 0.5) * 1.0
        self.target[idx] = (torch.rand(len(idx), 3, generator=self.g) - 0.5) * 1.0
        self.t[idx] = 0
        self.a[idx] = 0

    def _obs(self):
        quat = torch.tensor([[1.0, 0, 0, 0]]).expand(self.num_envs, 4)
        return {"agent": {"qpos": self.q.clone()},
                "extra": {"joint_sin": self.q.sin(), "joint_cos": self.q.cos(), "prev_action": self.a.clone(),
                          "keypoint_pose": torch.cat([self.target, quat], -1)}}

    def _info(self):
        d = (self.q - self.target).norm(dim=-1)
        z = torch.zeros(self.num_envs)
        return {"success": d < 0.05, "reward/dist": d, "reward/dist_coarse": 1 - torch.tanh(d / 0.3),
                "reward/dist_fine": 1 - torch.tanh(d / 0.05), "reward/ori_err": z, "reward/action_l2": z,
                "reward/action_rate": z, "reward/joint_vel": z}

    def reset(self, seed=None, options=None):
        self._reset(torch.arange(self.num_envs))
        return self._obs(), self._info()

    def step(self, actions):
        self.a = actions.clone()
        self.q = self.q + 0.1 * actions[:, :3].clamp(-1, 1)
        self.t += 1
        obs, info = self._obs(), self._info()
        trunc = self.t >= 20
        term = torch.zeros_like(trunc)
        if trunc.any():
            fo, fi = obs, info
            self._reset(torch.nonzero(trunc)[:, 0])
            obs, info = self._obs(), self._info()
            info.update(final_observation=fo, final_info=fi, _final_info=trunc, _final_observation=trunc)
        return obs, torch.zeros(self.num_envs), term, trunc, info


def test_ppo_learns_a_tiny_batched_env(tmp_path):
    """From scratch, PPO brings three joints to commanded angles: the mean error left at the end
    of an episode falls below a third of where it started."""
    torch.manual_seed(0)
    env = ToyJointReach(64)
    cfg = ActuatorConfig(3, arch="mlp", mlp_hidden=(64, 64), head_hidden=(64,), init_log_std=-0.5)
    runner = OnPolicyRunner(env, cfg, PPOConfig(num_steps=20, num_minibatches=4, num_epochs=5, lr=1e-3, gamma=0.9),
                            RewardCurriculum.constant(),
                            RunnerConfig(total_steps=20 * 64 * 80, log_dir=str(tmp_path), progress=False,
                                         save_every=1000))
    from roboseek_ms.policy.actor_critic import actuator_inputs

    def final_error():
        probe = ToyJointReach(256, seed=7)
        obs, _ = probe.reset()
        for _ in range(19):
            a = runner.policy.act(actuator_inputs(obs, 3), deterministic=True)[0]
            obs, _, _, _, info = probe.step(torch.cat([a, torch.ones(256, 1)], -1))
        return float(info["reward/dist"].mean())

    before = final_error()
    runner.learn()
    after = final_error()
    assert after < before / 3, (before, after)
    first = sum(h["reward/mean"] for h in runner.history[:5])
    last = sum(h["reward/mean"] for h in runner.history[-5:])
    assert last > first


def test_dagger_from_the_ik_expert_learns(tmp_path):
    """DAgger fits the IK expert's actions on held-out states, brings the arm closer and reaches
    held-out keypoints: 40 iterations (15 left the held-out success at 1.6 %, too little to tell
    learning from noise)."""
    from roboseek_ms.policy.actor_critic import actuator_inputs
    from roboseek_ms.rl.imitation import ImitationConfig, TwinIKExpert, held_out_success, pretrain_from_ik

    torch.manual_seed(0)
    runner = _runner(tmp_path, total_iters=1, half=(0.04, 0.06, 0.03))
    probe = KinematicReachEnv("piper", 256, attention_space=runner.env.attention_space, seed=11)
    obs, _ = probe.reset(seed=11)
    expert = TwinIKExpert(probe)
    expert.replan(torch.arange(256))
    labels, inputs = expert.action(), actuator_inputs(obs, 6)

    def held_out_loss():
        with torch.no_grad():
            return float(((runner.policy(inputs)[0] - labels)[expert.valid] ** 2).mean())

    loss0, dist0 = held_out_loss(), _final_distance(runner)
    success0 = held_out_success(runner.policy, "piper", runner.env.attention_space)
    env = KinematicReachEnv("piper", 64, attention_space=runner.env.attention_space, seed=5)
    hist = pretrain_from_ik(runner.policy, env, ImitationConfig(steps=64 * 16 * 40, updates_per_rollout=16,
                                                                batch_size=512, eval_every=40), progress=False)
    assert held_out_loss() < 0.5 * loss0, (loss0, held_out_loss())
    assert _final_distance(runner) < 0.9 * dist0
    # held-out success (128 twin keypoints, deterministic), evaluated after the last iteration
    # only; measured: 0.0 before training, 0.48 after (0.30 and 0.66 with the training twin
    # seeded 6 or 7 instead of 5; after 15 iterations 0.016): at least 0.25, and up by 0.2
    assert [h["iteration"] for h in hist if h["eval/success_rate"] == h["eval/success_rate"]] == [39]
    after = hist[-1]["eval/success_rate"]
    assert after >= 0.25 and after >= success0 + 0.2, (success0, after)


def test_resume_reproduces_the_same_next_update(tmp_path):
    a = _runner(tmp_path / "a", total_iters=3, num_envs=16)
    snapshot = tmp_path / "after2.pt"

    def keep(runner, metrics):
        if runner.iteration == 2:
            runner.save(snapshot)

    a.learn(on_iteration=keep)
    b = _runner(tmp_path / "b", total_iters=3, num_envs=16, seed=99)  # seed is restored from the checkpoint
    shutil.copy(snapshot, tmp_path / "b_ckpt.pt")
    b.load(tmp_path / "b_ckpt.pt", resume=True)
    assert b.iteration == 2
    b.learn()
    assert b.iteration == 3
    for (name, pa), pb in zip(a.policy.state_dict().items(), b.policy.state_dict().values()):
        assert torch.equal(pa, pb), name
    assert a.history[-1]["loss/policy"] == b.history[-1]["loss/policy"]


def test_ppo_update_sees_the_inputs_the_rollout_acted_on():
    """With input noise on, the first minibatch's ratio is exactly 1 (no policy change yet)."""
    policy = ActorCritic(ActuatorConfig(2, arch="mlp", mlp_hidden=(8, 8), head_hidden=(8,), obs_noise_std=0.05,
                                        init_log_std=-2.5))
    shapes = {"joint_sin": (2,), "joint_cos": (2,), "joint_pos": (2,), "prev_action": (2,), "keypoint_pose": (7,)}
    ppo = PPO(policy, PPOConfig(num_steps=4, num_minibatches=1, num_epochs=1, lr=0.0), 8, shapes, 2)
    g = torch.Generator().manual_seed(0)
    for _ in range(4):
        inputs = {k: torch.randn(8, *s, generator=g) for k, s in shapes.items()}
        ppo.act(inputs)
        ppo.process_env_step(torch.randn(8, generator=g), torch.zeros(8, dtype=torch.bool),
                             torch.zeros(8, dtype=torch.bool))
    ppo.compute_returns(torch.zeros(8))
    stats = ppo.update()
    assert abs(stats["approx_kl"]) < 1e-6 and stats["clip_fraction"] == 0.0
