"""Bad flags and options get a message that names the flag or option, the value and what is valid."""

import gymnasium as gym
import pytest
import torch

import roboseek_ms  # noqa: F401
from roboseek_ms.cli import main


@pytest.mark.parametrize("args", [
    ["capture", "--views", "0"],
    ["capture", "--width", "0"],
    ["capture", "--height", "-3"],
    ["eval-actuator", "--episodes", "0"],
    ["eval-actuator", "--num-envs", "0"],
    ["eval", "--trials", "0"],
    ["pipeline", "--trials", "0"],
    ["pipeline", "--views", "0"],
    ["render", "--episodes", "0"],
])
def test_counts_must_be_positive_when_the_flags_are_parsed(args, capsys):
    with pytest.raises(SystemExit) as e:
        main(args)
    assert e.value.code == 2
    err = " ".join(capsys.readouterr().err.split())
    assert f"Error parsing {args[1]}: must be a positive integer (>= 1), got {args[2]}" in err, err


def test_a_capture_config_of_no_views_is_refused():
    from roboseek_ms.reconstruct.capture import CaptureConfig

    with pytest.raises(ValueError, match=r"CaptureConfig.views \(--views\) must be an integer >= 1, got 0"):
        CaptureConfig(views=0)


@pytest.mark.parametrize("env_id", ["RoboSeek-Reach-v1", "RoboSeek-DrawerPlacing-v1"])
def test_an_unknown_obs_mode_lists_the_valid_ones(env_id):
    with pytest.raises(ValueError, match=rf"{env_id}: unknown obs_mode 'bogus'; valid: \['state', 'state_dict', "
                                         r"'none', 'sensor_data', 'pointcloud', 'rgbd'\], or camera textures joined by '\+'"):
        gym.make(env_id, obs_mode="bogus")


def test_reach_reset_options_need_the_pose_whole():
    env = gym.make("RoboSeek-Reach-v1", robot_uids="piper", obs_mode="state_dict")
    try:
        env.reset(seed=0)
        with pytest.raises(ValueError, match=r"'keypoint_quat' missing; give keypoint_pos \[1, 3\] and keypoint_quat "
                                             r"\[1, 4\] \(wxyz\) together"):
            env.reset(seed=0, options={"keypoint_pos": torch.tensor([[0.3, 0.0, 0.2]])})
        with pytest.raises(ValueError, match=r"'keypoint_pos' missing"):
            env.reset(seed=0, options={"keypoint_quat": torch.tensor([[1.0, 0, 0, 0]])})
        with pytest.raises(ValueError, match=r"'keypoint_pos' must hold \[1, 3\] values .* got shape \[2\]"):
            env.reset(seed=0, options={"keypoint_pos": torch.tensor([0.3, 0.0]), "keypoint_quat": torch.tensor([[1.0, 0, 0, 0]])})
        obs, _ = env.reset(seed=0, options={"keypoint_pos": torch.tensor([[0.3, 0.0, 0.2]]),
                                            "keypoint_quat": torch.tensor([[1.0, 0, 0, 0]])})
        assert torch.allclose(obs["extra"]["keypoint_pose"][0, :3], torch.tensor([0.3, 0.0, 0.2]))
    finally:
        env.close()
