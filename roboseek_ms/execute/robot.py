"""The robot as a method sees it (DESIGN.md, "The boundary: what a method may see").

:func:`robot_view` wraps a task env into a :class:`RobotView`, the only thing the executor and a
method get: the task camera's RGB-D (with the world's depth noise and holes, the intrinsics, and
an extrinsic calibration that is off by the episode's drawn error), proprioception (arm joint
positions with encoder noise, the gripper's opening, the TCP pose and the arm's link origins by
the robot's own forward kinematics on those noisy joints), the time, and commands (arm and gripper). It has no path to the
env: no ``unwrapped``, no scene, no object poses, no keypoints, no predicates. Asking for any of
them raises :class:`BoundaryError` naming what was asked for.

The same view serves both worlds: in the sim world its noise is off (that world's ``RobotGap``
is ``none()``), so what CEM learns through it is what the robot does in proxy-real.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from roboseek_ms.agents.model import robot_model
from roboseek_ms.perception.camera import CameraView
from roboseek_ms.utils.geometry import axis_angle_to_quat, matrix_to_quat, quat_mul, quat_to_matrix

_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
_PRIVILEGED = ("unwrapped", "env", "scene", "agent", "objects", "keypoint_pose", "keypoint_names", "task_steps",
               "evaluate", "get_info", "get_state_dict", "step_index", "packages", "world_params", "drawer_opening",
               "placements", "cabinet", "banana", "_env", "robot")


class BoundaryError(AttributeError):
    """A method asked for something beyond the robot's sensors."""


@dataclass(frozen=True)
class RobotFacts:
    """What the robot knows of itself: its uid, arm joint count, the largest joint step per control
    step, its rest pose and where its base stands in the world (the mounting, measured once)."""

    uid: str
    dof: int
    arm_delta_limit: torch.Tensor
    rest_qpos: torch.Tensor
    base_pos: torch.Tensor
    base_quat: torch.Tensor
    gripper_open: float
    gripper_closed: float
    """The closing command's joint target (below contact, to squeeze)."""
    gripper_min: float
    """The driven finger's joint reading when fully closed on nothing (its lower limit)."""
    control_freq: int


class RobotView:
    """Sensors and commands of the robot in a task env (module docstring). Build with
    :func:`robot_view`."""

    __slots__ = ("facts", "num_envs", "_read", "_send", "_camera", "_time", "_noise")

    def __init__(self, facts: RobotFacts, num_envs: int, read, send, camera, time, noise):
        object.__setattr__(self, "facts", facts)
        object.__setattr__(self, "num_envs", num_envs)
        object.__setattr__(self, "_read", read)
        object.__setattr__(self, "_send", send)
        object.__setattr__(self, "_camera", camera)
        object.__setattr__(self, "_time", time)
        object.__setattr__(self, "_noise", noise)

    def __getattr__(self, name):
        if name in _PRIVILEGED or name.startswith("__"):
            raise BoundaryError(f"RobotView: {name!r} is beyond what the robot senses; a method sees the task camera "
                                f"(camera()), joints (joint_positions()), the gripper (gripper_opening()), the TCP and "
                                f"the links by its own FK (tcp_pose(), link_positions()) and the time (time())")
        raise AttributeError(f"RobotView has no {name!r}")

    def __setattr__(self, name, value):
        raise BoundaryError(f"RobotView is read-only (tried to set {name!r})")

    def __reduce__(self):
        raise BoundaryError("RobotView cannot be pickled (it would carry the env across the boundary)")

    # ------------------------------------------------------------------ sensors
    def joint_positions(self) -> torch.Tensor:
        """[N, dof] arm joint positions (rad) as the encoders read them."""
        return self._read("qpos")

    def gripper_opening(self) -> torch.Tensor:
        """[N] the driven finger's joint reading (the agent's units: open at ``facts.gripper_open``)."""
        return self._read("gripper")

    def tcp_pose(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(pos [N, 3], quat [N, 4] wxyz) of the TCP, world frame, by the robot's own FK on the
        encoder readings."""
        return self._read("tcp")

    def link_positions(self) -> torch.Tensor:
        """[N, L, 3] world: the origins of the arm's links from the base to the TCP, in chain
        order, by the robot's own FK on the encoder readings (to leave itself out of its depth)."""
        return self._read("links")

    def camera(self) -> list[CameraView]:
        """The task camera now, one :class:`CameraView` per env, with the calibrated (not the
        true) camera pose."""
        return self._camera()

    def time(self) -> int:
        """Control steps since the episode began."""
        return self._time()

    # ------------------------------------------------------------------ commands
    def command(self, arm: torch.Tensor, gripper: torch.Tensor) -> None:
        """One control step: normalised joint steps ``arm`` [N, dof] and gripper [N] (+1 open, -1
        closed)."""
        self._send(arm, gripper)


def _camera_error(gen: np.random.Generator, rot_std: float, pos_std: float) -> np.ndarray:
    """A 4x4 rigid error: the calibrated camera pose is the true one composed with this."""
    T = np.eye(4)
    rv = gen.normal(0.0, rot_std, 3) if rot_std > 0 else np.zeros(3)
    ang = float(np.linalg.norm(rv))
    if ang > 0:
        q = axis_angle_to_quat(torch.as_tensor(rv / ang, dtype=torch.float64), torch.tensor(ang, dtype=torch.float64))
        T[:3, :3] = quat_to_matrix(q).numpy()
    T[:3, 3] = gen.normal(0.0, pos_std, 3) if pos_std > 0 else 0.0
    return T


def robot_view(env, seed: int = 0, on_step=None) -> RobotView:
    """The :class:`RobotView` of ``env``'s robot for an episode: sensor noise of the world's
    ``RobotGap`` drawn from ``seed`` (the camera's extrinsic error once, encoder and depth noise
    per reading). ``on_step()``: called after every control step (the harness records videos and
    the judge's per-step state there, outside the method's reach)."""
    u = env.unwrapped
    agent = u.agent
    gap = u.robot_gap
    model = robot_model(u.robot_uids)
    dof = model.chain.dof
    base = agent.robot.pose
    finger = agent.robot.active_joints_map[agent.gripper_joint_names[0]]
    driven = finger.active_index[0]
    facts = RobotFacts(u.robot_uids, dof, torch.as_tensor(agent.arm_delta_limit, dtype=torch.float64),
                       torch.as_tensor(agent.keyframes["rest"].qpos, dtype=torch.float64)[:dof],
                       base.p[0].cpu().clone(), base.q[0].cpu().clone(),
                       float(agent.gripper_open), float(agent.gripper_closed),
                       float(finger.get_limits().reshape(-1)[0]), int(u.control_freq))
    gen = np.random.default_rng(seed)
    tgen = torch.Generator().manual_seed(seed)
    cam_err = _camera_error(gen, gap.camera_rot_error, gap.camera_pos_error)
    base_R = quat_to_matrix(facts.base_quat.double())
    t0 = {"steps": int(u.elapsed_steps.max())}

    def read(what: str):
        q = agent.arm_qpos.cpu().double()
        if gap.encoder_noise > 0:
            q = q + torch.randn(q.shape, generator=tgen, dtype=torch.float64) * gap.encoder_noise
        if what == "qpos":
            return q.float()
        if what == "gripper":
            return agent.robot.get_qpos()[:, driven].cpu().float()
        if what == "links":
            links = model.chain.forward(q, all_links=True)
            return (torch.stack([T[:, :3, 3] for T in links.values()], 1) @ base_R.T + facts.base_pos.double()).float()
        T = model.chain.forward(q)
        p = T[:, :3, 3] @ base_R.T + facts.base_pos.double()
        R = base_R @ T[:, :3, :3]
        return p.float(), matrix_to_quat(R).float()

    def send(arm, gripper):
        a = torch.cat([arm.cpu().float(), gripper.cpu().float().reshape(-1, 1)], -1)
        env.step(a.to(u.device) if u.gpu_sim_enabled else a)
        if on_step is not None:
            on_step()

    def camera():
        imgs = u.task_camera_images()
        views = []
        for e in range(u.num_envs):
            depth = imgs["depth"][e].cpu().numpy().astype(np.float32)
            if gap.depth_noise_coeff > 0:
                depth = depth + gen.normal(0.0, 1.0, depth.shape).astype(np.float32) * gap.depth_noise_coeff * depth ** 2
            if gap.depth_hole_prob > 0:
                depth = np.where(gen.random(depth.shape) < gap.depth_hole_prob, 0.0, depth).astype(np.float32)
            true = imgs["cam2world_gl"][e].cpu().numpy().astype(float) @ _GL_TO_CV
            views.append(CameraView(imgs["rgb"][e].cpu().numpy(), depth, imgs["intrinsic"][e].cpu().numpy(),
                                    true @ cam_err, pixel_center=0.5))
        return views

    def time():
        return int(u.elapsed_steps.max()) - t0["steps"]

    return RobotView(facts, u.num_envs, read, send, camera, time, {"camera_error": cam_err})


def true_camera(env) -> list[CameraView]:
    """The task camera as it truly is (noise-free depth, the true pose): for the judge and for the
    VLM stand-in, which sees the image, never for a method."""
    u = env.unwrapped
    imgs = u.task_camera_images()
    return [CameraView(imgs["rgb"][e].cpu().numpy(), imgs["depth"][e].cpu().numpy(), imgs["intrinsic"][e].cpu().numpy(),
                       imgs["cam2world_gl"][e].cpu().numpy().astype(float) @ _GL_TO_CV, pixel_center=0.5)
            for e in range(u.num_envs)]


def to_base(facts: RobotFacts, pos: torch.Tensor, quat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """World poses -> the robot base frame."""

    R = quat_to_matrix(facts.base_quat.to(pos))
    p = (pos - facts.base_pos.to(pos)) @ R
    qinv = facts.base_quat.to(quat) * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=quat.dtype)
    return p, quat_mul(qinv.expand_as(quat), quat)
