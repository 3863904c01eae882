import gymnasium as gym
import pytest

import roboseek_ms
from roboseek_ms.agents import ROBOT_UIDS
from roboseek_ms.tasks.registry import env_ids

ENV_IDS = tuple(env_ids())


def test_every_env_id_is_registered_with_gymnasium_and_maniskill():
    from mani_skill.utils.registration import REGISTERED_ENVS

    assert ENV_IDS, "no env ids"
    for env_id in ENV_IDS:
        assert env_id in gym.registry, env_id
        assert env_id in REGISTERED_ENVS, env_id


def test_every_robot_uid_is_a_registered_agent():
    from mani_skill.agents.registration import REGISTERED_AGENTS

    assert set(ROBOT_UIDS) == {"kinova_gen3", "piper"}
    for uid in ROBOT_UIDS:
        assert uid in REGISTERED_AGENTS, uid


@pytest.mark.parametrize("uid", ROBOT_UIDS)
def test_module_colon_id_form_makes_the_env(uid):
    env = gym.make("roboseek_ms:RoboSeek-Reach-v1", robot_uids=uid)
    try:
        obs, _ = env.reset(seed=0)
        assert env.unwrapped.robot_uids == uid
        assert obs.shape[0] == 1
    finally:
        env.close()


def test_unknown_robot_uid_names_the_valid_ones():
    with pytest.raises(ValueError, match=r"unknown robot_uids 'ur5'.*kinova_gen3.*piper"):
        gym.make("RoboSeek-Reach-v1", robot_uids="ur5")


def test_download_prompt_is_refused_not_asked():
    from mani_skill.utils import download_asset

    from roboseek_ms._no_prompt import AssetDownloadRefused

    with pytest.raises(AssetDownloadRefused, match="never downloads"):
        download_asset.prompt_yes_no("Robot x has assets available for download.")
    assert roboseek_ms.__version__
