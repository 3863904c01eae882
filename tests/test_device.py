"""The learner's device and the env's: tensors cross between them in DeviceEnv only.

This machine has no GPU, so a second device is torch's ``meta`` device (tensors with shapes and
no data): enough to see that every tensor lands where it should."""

import pytest
import torch

from roboseek_ms.policy.actor_critic import ActorCritic, ActuatorConfig
from roboseek_ms.rl.device import DeviceEnv, env_device, resolve_device, tree_to
from roboseek_ms.rl.ppo import PPO, PPOConfig

META = torch.device("meta")


class RecordingEnv:
    """A batched env on ``device`` that records what it was given and ends env 0 every step."""

    num_envs = 2

    def __init__(self, device="cpu"):
        self.device = torch.device(device)
        self.seen_actions = None
        self.seen_options = None
        self.closed = False
        self.max_episode_steps = 7

    def _obs(self):
        return {"agent": {"qpos": torch.zeros(2, 3)}, "extra": {"keypoint_pose": torch.zeros(2, 7)}}

    def reset(self, seed=None, options=None):
        self.seen_options = options
        return self._obs(), {"success": torch.zeros(2, dtype=torch.bool)}

    def step(self, actions):
        self.seen_actions = actions
        done = torch.tensor([True, False])
        info = {"success": torch.zeros(2, dtype=torch.bool), "final_observation": self._obs(),
                "final_info": {"success": torch.ones(2, dtype=torch.bool)}, "_final_info": done,
                "names": ["a", "b"], "count": 3}
        return self._obs(), torch.zeros(2), torch.zeros(2, dtype=torch.bool), done, info

    def close(self):
        self.closed = True


def _devices(tree):
    if isinstance(tree, torch.Tensor):
        return {tree.device}
    if isinstance(tree, dict):
        return set().union(*(_devices(v) for v in tree.values())) if tree else set()
    if isinstance(tree, (list, tuple)):
        return set().union(*(_devices(v) for v in tree)) if tree else set()
    return set()


def test_tree_to_moves_every_tensor_and_keeps_the_rest():
    tree = {"a": torch.zeros(2), "b": [torch.ones(1), ("x", torch.zeros(3))], "c": 5, "d": "text"}
    moved = tree_to(tree, META)
    assert _devices(moved) == {META}
    assert moved["c"] == 5 and moved["d"] == "text" and moved["b"][1][0] == "x"
    assert isinstance(moved["b"], list) and isinstance(moved["b"][1], tuple)
    assert moved["b"][1][1].shape == (3,)


def test_device_env_delivers_everything_on_the_learner_device():
    env = DeviceEnv(RecordingEnv("cpu"), META)
    obs, info = env.reset(seed=0)
    assert _devices((obs, info)) == {META}
    out = env.step(torch.zeros(2, 4))
    assert _devices(out) == {META}, "obs, reward, flags, info and the nested final_info all move"
    assert out[4]["names"] == ["a", "b"] and out[4]["count"] == 3
    assert env.num_envs == 2 and env.max_episode_steps == 7  # the rest is the env's
    env.close()
    assert env.env.closed


def test_device_env_sends_actions_and_reset_options_to_the_env_device():
    inner = RecordingEnv(META)
    env = DeviceEnv(inner, "cpu")
    env.step(torch.zeros(2, 4))
    assert inner.seen_actions.device == META
    env.reset(options={"env_idx": torch.tensor([1]), "keypoint_pos": torch.zeros(1, 3)})
    assert _devices(inner.seen_options) == {META}


def test_device_env_on_one_device_passes_objects_through():
    inner = RecordingEnv("cpu")
    env = DeviceEnv(inner, "cpu")
    a = torch.zeros(2, 4)
    env.step(a)
    assert inner.seen_actions is a
    with pytest.raises(AttributeError):
        _ = env.no_such_attribute


def test_resolve_device():
    assert resolve_device("auto", RecordingEnv(META)) == META
    assert resolve_device("auto", object()) == torch.device("cpu")  # an env that does not say
    assert env_device(DeviceEnv(RecordingEnv("cpu"), META)) == META
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="--device: 'gpu0'"):
        resolve_device("gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="needs CUDA"):
            resolve_device("cuda")


def test_ppo_stores_rollouts_where_the_policy_lives():
    policy = ActorCritic(ActuatorConfig(num_joints=3, embed_dim=12, ff_dim=24, num_layers=1)).to(META)
    ppo = PPO(policy, PPOConfig(num_steps=4, num_minibatches=2), 5, {"joint_sin": (3,)}, 3)
    s = ppo.storage
    assert _devices((s.inputs, s.actions, s.values, s.terminated, s.returns)) == {META}
    batches = list(s.minibatches(2, torch.Generator().manual_seed(0)))
    assert len(batches) == 2 and _devices(batches) == {META}
