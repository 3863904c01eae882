"""A plain tabletop: ground, a table whose top is z = 0, the robot base at the origin facing +x."""

from __future__ import annotations

import numpy as np
import sapien

TABLE_TOP_Z = 0.0
TABLE_HEIGHT = 0.75
TABLE_X = (-0.35, 0.95)
TABLE_Y = (-0.8, 0.8)
TEXTURES = ("rgb", "depth", "segmentation", "position", "normal", "albedo")


def check_obs_mode(env_id: str, obs_mode) -> None:
    """An obs mode ManiSkill takes, or a ValueError listing the valid ones (ManiSkill's own
    message names the textures only)."""
    if obs_mode is None:
        return
    from mani_skill.envs.sapien_env import BaseEnv
    from mani_skill.envs.utils.observations import parse_obs_mode_to_struct

    named = [m for m in BaseEnv.SUPPORTED_OBS_MODES if m != "any_textures"] + ["rgbd"]
    if obs_mode in named:
        return
    try:
        parse_obs_mode_to_struct(obs_mode)
    except (AssertionError, ValueError, KeyError) as e:
        raise ValueError(f"{env_id}: unknown obs_mode {obs_mode!r}; valid: {named}, or camera textures joined by "
                         f"'+' (each one of {list(TEXTURES)}, e.g. 'rgb+depth')") from e


def build_tabletop(scene, color=(0.55, 0.42, 0.30, 1.0)):
    """Adds a static table and a ground plane to a ManiSkill scene; returns the table actor."""
    hx = (TABLE_X[1] - TABLE_X[0]) / 2
    hy = (TABLE_Y[1] - TABLE_Y[0]) / 2
    hz = 0.025
    center = [(TABLE_X[0] + TABLE_X[1]) / 2, (TABLE_Y[0] + TABLE_Y[1]) / 2, TABLE_TOP_Z - hz]
    b = scene.create_actor_builder()
    mat = sapien.render.RenderMaterial(base_color=list(color), roughness=0.7)
    b.add_box_collision(half_size=[hx, hy, hz])
    b.add_box_visual(half_size=[hx, hy, hz], material=mat)
    leg_h = (TABLE_HEIGHT - 2 * hz) / 2
    leg_mat = sapien.render.RenderMaterial(base_color=[0.3, 0.3, 0.32, 1.0])
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.add_box_visual(
                pose=sapien.Pose([sx * (hx - 0.05), sy * (hy - 0.05), -hz - leg_h]),
                half_size=[0.025, 0.025, leg_h],
                material=leg_mat,
            )
    b.initial_pose = sapien.Pose(center)
    table = b.build_static(name="table")

    g = scene.create_actor_builder()
    g.add_plane_collision(sapien.Pose(p=[0, 0, TABLE_TOP_Z - TABLE_HEIGHT], q=[0.7071068, 0, -0.7071068, 0]))
    g.add_box_visual(
        pose=sapien.Pose([0, 0, TABLE_TOP_Z - TABLE_HEIGHT - 0.005]),
        half_size=[4, 4, 0.005],
        material=sapien.render.RenderMaterial(base_color=[0.82, 0.83, 0.85, 1.0]),
    )
    g.initial_pose = sapien.Pose()
    g.build_static(name="ground")
    return table


def build_keypoint_marker(scene, name: str = "keypoint", radius: float = 0.012, color=(0.9, 0.1, 0.1, 1.0)):
    """A visual-only marker of a keypoint pose: a sphere and a stick along the approach axis (z)."""
    b = scene.create_actor_builder()
    b.add_sphere_visual(radius=radius, material=sapien.render.RenderMaterial(base_color=list(color)))
    # capsules run along x in SAPIEN: turn x onto z
    q_x_to_z = [np.cos(-np.pi / 4), 0, np.sin(-np.pi / 4), 0]
    b.add_capsule_visual(
        pose=sapien.Pose([0, 0, -0.035], q_x_to_z),
        radius=radius * 0.3,
        half_length=0.03,
        material=sapien.render.RenderMaterial(base_color=[0.1, 0.6, 0.95, 1.0]),
    )
    b.initial_pose = sapien.Pose([0, 0, 0.3])
    return b.build_kinematic(name=name)


def reset_robot_to_rest(agent, b: int, qpos_noise: float):
    """Put ``b`` sub-scenes' robots at the ``rest`` keyframe with Gaussian noise on the arm joints
    and the base at the origin; returns the qpos set (call inside ``torch.device(env.device)``)."""
    import torch

    rest = torch.as_tensor(agent.keyframes["rest"].qpos, dtype=torch.float32)
    qpos = rest.expand(b, -1).clone()
    n_arm = len(agent.arm_joint_names)
    qpos[:, :n_arm] += torch.randn(b, n_arm) * qpos_noise
    agent.reset(qpos)
    agent.robot.set_pose(sapien.Pose())
    return qpos
