"""IKER's training world: a stage's keypoint scene with the robot's kinematics, batched in torch.

IKER trains its policies in a simulation of the scene rebuilt from the camera, with domain
randomisation, and deploys them with IK-based control (notes/baselines.md, section 2). On this
2-core CPU a physics simulation per stage is out of the budget, so the world here is kinematic:
the arm is the robot's own kinematic chain driven through the twin's fitted first-order model of
the PD drive (``roboseek_ms.tasks.reach_twin.TWIN_DYNAMICS``, its gains drawn per episode), the
objects are their keypoints only (what is grasped moves with the hand: the program's rigid-grasp
assumption), and there is no contact. The reward is the stage's reward program, nothing else.

Scenes (domain randomisation over the keypoints): each perceived keypoint is drawn in a box of the
table workspace for its orientation rule (not from any scene's ground truth), its frame from the
rule with a random yaw; each derived keypoint follows from its frame step's keypoint by the step
table's nominal offset, as at trial time, plus 1 cm of noise. The policy sees the keypoints with
perception-like noise (per episode and per step).

Actions are ``pd_ee_delta_pose``-style: a TCP twist per control step in the TCP's own frame
(translation up to ``POS_STEP``, rotation vector up to ``ROT_STEP``), which :func:`ee_delta_to_joint` turns into
the arm's normalised joint step by damped least squares on the robot's own Jacobian, the same
function the trial runs (the harness's robot takes joint steps).
"""

from __future__ import annotations

import math

import torch

from roboseek_ms.agents import agent_class
from roboseek_ms.agents.kinematics import homogeneous, solve_ik
from roboseek_ms.agents.model import robot_model
from roboseek_ms.tasks.reach_twin import TWIN_DYNAMICS, TwinRandomization
from roboseek_ms.utils.geometry import quat_to_matrix

POS_STEP = 0.03
"""m of TCP translation per control step at a full action."""
ROT_STEP = 0.10
"""rad of TCP rotation per control step at a full action."""
DAMPING = 0.05
POS_SCALE = 5.0
"""Keypoint positions in the TCP frame are fed times this, clamped to +-3 (60 cm)."""
KEYPOINT_NOISE = (0.005, 0.002)
"""m: the observed keypoints' noise in training, per episode and per step."""

# Where perceived keypoints are drawn, by their orientation rule: the table workspace in front of
# the base (base frame, m): a front (a handle) stands at the table's far side, where the arm holds
# a horizontal grasp (the Gen3 does so from about 0.42 m out and keeps it on a 15 cm pull only
# from about 0.6 m), and higher than what lies on the table. Task-agnostic boxes, wider than any
# one task's layout.
WORKSPACE = {
    "front": ((0.62, -0.20, 0.04), (0.80, 0.20, 0.20)),
    "top_down_across": ((0.35, -0.50, 0.0), (0.65, 0.30, 0.08)),
    "down": ((0.35, -0.50, 0.0), (0.75, 0.30, 0.20)),
    # a vertical bar or an upright object seen from its face (the Piper's microwave handle and
    # onigiri stand 0.3-0.4 m out)
    "front_across": ((0.25, -0.30, 0.02), (0.70, 0.30, 0.25)),
    # an upright object grasped from the side the base sees (Pour Milk's cup at about 0.48 m)
    "side": ((0.35, -0.35, 0.02), (0.65, 0.35, 0.15)),
}
TASK_WORKSPACE = {
    # the Gen3 oven's handle stands nearer and higher than a drawer's (a front face 0.62 m out, the
    # bar 3 cm before it near the door's top, about 0.2 m up: the task's description); IKER trains
    # in the trial's own reconstructed scene, so a box around a task's layout is nearer to it than
    # the task-agnostic box, which missed this handle
    "RoboSeek-OvenPlacing-v1": {"front": ((0.50, -0.20, 0.10), (0.72, 0.20, 0.32))},
    # Pour Milk: the cup at about (0.48, -0.10), grasped 60 % up its 9 cm, the bowl's inside at
    # about (0.55, 0.15), a few cm up (the task's description), with a few cm to spare: drawn in the
    # task-agnostic boxes the bowl could lie beside, behind or under the cup, and the pour's tilt
    # about the lip (the hand turned 2 rad over the bowl) then led anywhere in the workspace
    "RoboSeek-PourMilk-v1": {"side": ((0.42, -0.17, 0.03), (0.53, -0.03, 0.08)),
                             "down": ((0.49, 0.08, 0.0), (0.61, 0.22, 0.06))},
    # Microwave Placing (Piper; the task's description): the plate lies on the table at about
    # (0.20, -0.35), nearer the base than the task-agnostic box for what lies on the table (from
    # 0.35 m out), so its keypoint had never been drawn where a trial perceives it; the door's
    # front 0.40 m out, its hinge 7 cm to the base's left and the bar near the free edge (y about
    # -0.22), the onigiri inside near the front on that side: in the task-agnostic front_across
    # box the bar lay anywhere across the base's front and the door's arc 30 cm to its left
    "RoboSeek-MicrowavePlacing-v1": {"down": ((0.14, -0.43, 0.0), (0.27, -0.27, 0.04)),
                                     "front_across": ((0.32, -0.30, 0.02), (0.52, -0.10, 0.22))},
    # Pour Food (the task's description): the pan at (0.55, 0.05) +- 3 cm, its handle's root 0.135 m
    # nearer the base, the lid's knob over the pan's middle; the plate at (0.45, -0.25) +- 3 cm. The
    # knob and the plate are both perceived pointing down, so they get a box each (by step name):
    # drawn from one `down` box the plate could lie under the pan, and the pour lead anywhere
    "RoboSeek-PourFood-v1": {"grasp_lid": ((0.50, 0.0, 0.05), (0.60, 0.10, 0.14)),
                             "top_down_across": ((0.37, -0.03, 0.01), (0.47, 0.13, 0.07)),
                             "pour_food": ((0.40, -0.30, 0.0), (0.50, -0.20, 0.04))},
    # Barbecue: the brush's grasp on its handle 27 mm up at (0.36, -0.34) +- 3 cm (the task-agnostic
    # box starts at 0.35 m out); the food's top over the grill at (0.55, 0) +- 3 cm, the skewers
    # +-2 cm / +-3 cm more on its rack, at a height the description does not give (a wide range)
    "RoboSeek-Barbecue-v1": {"top_down_across": ((0.32, -0.38, 0.015), (0.40, -0.30, 0.045)),
                             "down": ((0.50, -0.06, 0.05), (0.60, 0.06, 0.20))},
    # Drawer Pick-Out (Piper): the handle 0.47 m out with the drawer shut (the task's handle_x), its
    # approach pitched 0.47 rad down, below the front panel's top (0.18-0.22 m), +-1.5 cm / +-3 cm;
    # the banana lying along the drawer in the gap between the opened panel (the handle at 0.25 m)
    # and the carcass; the plate at (0.20, -0.28) +- 2 cm: nearer the base than the task-agnostic boxes. The frames'
    # yaw too: the cabinet turns +-0.08 rad and the banana +-0.15 more along the drawer, where the
    # top_down_across rule's +-90 degrees leaned the item grasp sideways, out of the Piper's reach
    "RoboSeek-DrawerPickOut-v1": {"front": ((0.45, -0.04, 0.06), (0.49, 0.04, 0.18), 0.1),
                                  "top_down_across": ((0.30, -0.08, 0.03), (0.44, 0.08, 0.14), 0.25),
                                  "down": ((0.16, -0.32, 0.0), (0.24, -0.24, 0.03))},
    # Scoop Cereal: the spoon's grip 27 mm up at (0.36, -0.34) +- 2 cm; the cereal bowl at (0.50,
    # -0.12) and the target bowl at (0.50, 0.15), +- 3 cm each, their `inside` a few cm up: both
    # perceived pointing down, so a box each by step name (one `down` box would put them anywhere,
    # on top of each other)
    "RoboSeek-ScoopCereal-v1": {"top_down_across": ((0.33, -0.37, 0.015), (0.39, -0.31, 0.045)),
                                "scoop": ((0.46, -0.16, 0.01), (0.54, -0.08, 0.05)),
                                "dump": ((0.46, 0.11, 0.01), (0.54, 0.19, 0.05))},
}
"""Per task, boxes replacing ``WORKSPACE``'s where its layout lies outside: keyed by orientation
rule, or by a step's name (that step's box, before its rule's: two perceived keypoints of one rule
that lie apart, the two bowls of Scoop Cereal)."""
SIDE_YAW = 0.6
"""rad: a side grasp's approach direction about the base's x axis (the base-to-object line over
the side box)."""
FRONT_YAW = 0.25  # rad: a front's approach direction, about the base's x axis
DERIVED_NOISE = 0.01  # m
MAX_LATENCY = 2
"""Control steps of actuation latency drawn per episode (0 to this) with domain randomisation."""


def ee_delta_to_joint(chain, q: torch.Tensor, action: torch.Tensor, delta_limit: torch.Tensor) -> torch.Tensor:
    """A ``pd_ee_delta_pose`` action [N, 6] in [-1, 1] (translation and rotation vector in the
    TCP's own frame, ManiSkill's "ee-aligned" frame) -> the arm's normalised joint step [N, dof]
    (``pd_joint_delta_pos``'s units, clamped to [-1, 1]) by damped least squares on the Jacobian
    at the joints ``q`` [N, dof] (the base frame, in which the Jacobian is)."""
    a = action.double().clamp(-1, 1)
    t, j = chain.forward_jacobian(q.double())
    r = t[:, :3, :3]
    v = (r @ (a[:, :3] * POS_STEP)[..., None])[..., 0]
    w = (r @ (a[:, 3:6] * ROT_STEP)[..., None])[..., 0]
    twist = torch.cat([v, w], -1)
    jt = j.transpose(-1, -2)
    eye = torch.eye(6, dtype=j.dtype)
    dq = (jt @ torch.linalg.solve(j @ jt + DAMPING**2 * eye, twist[..., None]))[..., 0]
    return (dq / delta_limit.double()).clamp(-1, 1).float()


def observation(q: torch.Tensor, ee_pos: torch.Tensor, ee_rot: torch.Tensor, kps: list, frames: list,
                gripper: torch.Tensor, rest: torch.Tensor, half_range: torch.Tensor) -> torch.Tensor:
    """The policy's input from what the real robot has: its joints, the TCP (own FK), the gripper
    state and the stage's keypoints (positions [N, 3] and frames [N, 3, 3], world) relative to the
    TCP. [N, 8 + dof + 9 K]."""
    rt = ee_rot.transpose(-1, -2).float()
    parts = [((q.float() - rest) / half_range).clamp(-3, 3), ee_rot[..., :, 0].float(), ee_rot[..., :, 1].float(),
             ee_pos[:, 2:3].float() * POS_SCALE, gripper.float()[:, None]]
    for p, f in zip(kps, frames):
        rel = (rt @ (p.float() - ee_pos.float())[..., None])[..., 0]
        rf = rt @ f.float()
        parts += [(rel * POS_SCALE).clamp(-3, 3), rf[..., :, 0], rf[..., :, 2]]
    return torch.cat(parts, -1)


def obs_dim(num_keypoints: int, dof: int = 7) -> int:
    """:func:`observation`'s width for ``num_keypoints`` and an arm of ``dof`` joints (the Gen3's
    7, the Piper's 6)."""
    return 8 + dof + 9 * num_keypoints


def _rule_frame(rule: str, b: int, gen: torch.Generator, yaw_range: float | None = None) -> torch.Tensor:
    """[b, 3, 3] frames as perception's rule makes them (z the approach, x across); ``yaw_range``:
    rad either side of the rule's middle yaw, replacing the rule's own (a task's layout box)."""
    if rule == "front":
        yaw = (torch.rand(b, generator=gen) * 2 - 1) * (FRONT_YAW if yaw_range is None else yaw_range)
        z = torch.stack([torch.cos(yaw), torch.sin(yaw), torch.zeros(b)], -1)
        y = torch.tensor([0.0, 0.0, 1.0]).expand(b, 3)
        frame = torch.stack([torch.linalg.cross(y, z), y, z], -1)
        return frame
    if rule in ("front_across", "side"):  # a level approach, the fingers closing level, the TCP's
        # x down (perception.geometry.front_across_quat and side_quat, without the tilt; a side's
        # approach follows the base-to-object line, drawn within SIDE_YAW)
        half = (FRONT_YAW if rule == "front_across" else SIDE_YAW) if yaw_range is None else yaw_range
        yaw = (torch.rand(b, generator=gen) * 2 - 1) * half
        z = torch.stack([torch.cos(yaw), torch.sin(yaw), torch.zeros(b)], -1)
        x = torch.tensor([0.0, 0.0, -1.0]).expand(b, 3)
        return torch.stack([x, torch.linalg.cross(z, x), z], -1)
    half = (math.pi / 2 if rule == "top_down_across" else None) if yaw_range is None else yaw_range
    # no draw for a rule without yaw (``down``): the generator's stream stays the one the existing
    # tasks' policies were trained on
    yaw = torch.zeros(b) if half is None else (torch.rand(b, generator=gen) * 2 - 1) * half
    c, s = torch.cos(yaw), torch.sin(yaw)
    x = torch.stack([c, s, torch.zeros(b)], -1)
    z = torch.tensor([0.0, 0.0, -1.0]).expand(b, 3)
    return torch.stack([x, torch.linalg.cross(z, x), z], -1)


def tilted(frame: torch.Tensor, rule: str, tilt: float) -> torch.Tensor:
    """``frame`` [b, 3, 3] pitched down by the step's ``tilt`` as perception pitches it
    (``perception.geometry.pitched``: about the frame's own x for ``front``; ``front_across_quat``:
    about its own y): trial-time frames of a tilted step (the oven's handle, 0.52 rad) were level
    in training before, a frame the policies had never seen."""
    if not tilt or rule not in ("front", "front_across"):
        return frame
    c, s = math.cos(tilt), math.sin(tilt)
    if rule == "front":
        r = torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    else:
        r = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return frame @ r


def sample_scene(program, steps, b: int, gen: torch.Generator, workspace: dict | None = None) -> tuple[dict, dict]:
    """Keypoints of ``b`` scenes (module docstring): positions [b, 3] and frames [b, 3, 3] by name.
    ``workspace``: boxes by orientation rule or by step name replacing ``WORKSPACE``'s (a step's
    own box first); a box's optional third entry is its frames' yaw range (rad either side)."""
    boxes = {**WORKSPACE, **(workspace or {})}
    by_step = {s.name: s for s in steps}
    pose: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
    for s in steps:  # in the task's order: a derived step's frame step comes first
        if s.frame is None:
            box = boxes.get(s.name, boxes[s.orient])
            lo, hi = (torch.tensor(v, dtype=torch.float32) for v in box[:2])
            yaw = float(box[2]) if len(box) > 2 else None
            pose[s.name] = (lo + (hi - lo) * torch.rand(b, 3, generator=gen),
                            tilted(_rule_frame(s.orient, b, gen, yaw), s.orient, float(getattr(s, "tilt", 0.0))))
        else:
            fp, fr = pose[s.frame]
            off_p = torch.as_tensor(s.offset[0], dtype=torch.float32)
            off_r = quat_to_matrix(torch.as_tensor(s.offset[1], dtype=torch.float32))
            p = fp + (fr @ off_p) + torch.randn(b, 3, generator=gen) * DERIVED_NOISE
            pose[s.name] = (p, fr @ off_r)
    kp = {k: pose[by_step[st].name][0] for k, st in program.keypoints.items()}
    frame = {k: pose[by_step[st].name][1] for k, st in program.keypoints.items()}
    return kp, frame


class StageWorld:
    """``num_envs`` episodes of one stage (module docstring). ``starts``: a pool of (scene, joint
    positions) to begin from (the previous stage's ends); None: fresh scenes from the rest pose."""

    def __init__(self, program, stage, steps, uid: str, num_envs: int, seed: int = 0, starts: dict | None = None,
                 pool: int = 512, randomize: bool = True, workspace: dict | None = None):
        self.program, self.stage, self.steps = program, stage, list(steps)
        self.uid, self.num_envs, self.randomize = uid, num_envs, randomize
        self.model = robot_model(uid)
        self.chain = self.model.chain
        self.n = self.chain.dof
        cls = agent_class(uid)
        self.delta = torch.as_tensor(cls.arm_delta_limit, dtype=torch.float32)
        self.rest = torch.as_tensor(cls.keyframes["rest"].qpos[: self.n], dtype=torch.float32)
        self.lower, self.upper = self.model.lower.float(), self.model.upper.float()
        self.half_range = ((self.upper - self.lower) / 2).clamp(max=math.pi)
        beta, rho = TWIN_DYNAMICS[uid]
        self.beta0, self.rho0 = torch.tensor(beta), torch.tensor(rho)
        self.dr = TwinRandomization()
        self.gen = torch.Generator().manual_seed(seed)
        self.gripper_value = 1.0 if stage.gripper == "open" else 0.0
        if starts is None:
            kp, frame = sample_scene(program, self.steps, pool, self.gen, workspace)
            q = self.rest.expand(pool, self.n).clone()
            starts = {"kp": kp, "frame": frame, "q": q}
        self.pool = starts
        self.pool_size = starts["q"].shape[0]
        N, n = num_envs, self.n
        self.q, self.dq = torch.zeros(N, n), torch.zeros(N, n)
        self.beta, self.rho = torch.zeros(N, n), torch.zeros(N, n)
        self.kp = {k: torch.zeros(N, 3) for k in program.keypoints}
        self.frame = {k: torch.eye(3).repeat(N, 1, 1) for k in program.keypoints}
        self.obs_bias = {k: torch.zeros(N, 3) for k in stage.observe}
        self.elapsed = torch.zeros(N, dtype=torch.long)
        self.gripper = torch.full((N,), self.gripper_value)
        self.latency = torch.zeros(N, dtype=torch.long)
        self.queue = torch.zeros(MAX_LATENCY + 1, N, n)  # queue[k]: the arm command of k steps ago

    def _reset_idx(self, idx: torch.Tensor) -> None:
        b = len(idx)
        if b == 0:
            return
        pick = torch.randint(self.pool_size, (b,), generator=self.gen)
        for k in self.kp:
            self.kp[k][idx] = self.pool["kp"][k][pick]
            self.frame[k][idx] = self.pool["frame"][k][pick]
        noise = 0.02 if self.randomize else 0.0
        q = self.pool["q"][pick] + torch.randn(b, self.n, generator=self.gen) * noise
        self.q[idx] = torch.minimum(torch.maximum(q, self.lower), self.upper)
        if self.randomize:
            lo, hi = self.dr.beta_scale
            self.beta[idx] = self.beta0 * (lo + (hi - lo) * torch.rand(b, self.n, generator=self.gen))
            lo, hi = self.dr.rho_delta
            self.rho[idx] = (self.rho0 + lo + (hi - lo) * torch.rand(b, self.n, generator=self.gen)).clamp(0, 0.9)
            for k in self.obs_bias:
                self.obs_bias[k][idx] = torch.randn(b, 3, generator=self.gen) * KEYPOINT_NOISE[0]
            self.latency[idx] = torch.randint(MAX_LATENCY + 1, (b,), generator=self.gen)
        else:
            self.latency[idx] = 0
            self.beta[idx], self.rho[idx] = self.beta0, self.rho0
            for k in self.obs_bias:
                self.obs_bias[k][idx] = 0.0
        self.dq[idx] = 0.0
        self.queue[:, idx] = 0.0
        self.elapsed[idx] = 0

    def tcp(self) -> tuple[torch.Tensor, torch.Tensor]:
        t = self.chain.forward(self.q.double())
        return t[:, :3, 3].float(), t[:, :3, :3].float()

    def _obs(self, ee_pos, ee_rot) -> torch.Tensor:
        step_noise = KEYPOINT_NOISE[1] if self.randomize else 0.0
        kps = [self.kp[k] + self.obs_bias[k] + torch.randn(self.num_envs, 3, generator=self.gen) * step_noise
               for k in self.stage.observe]
        return observation(self.q, ee_pos, ee_rot, kps, [self.frame[k] for k in self.stage.observe], self.gripper,
                           self.rest, self.half_range)

    def _judge(self, ee_pos, ee_rot):
        args = (ee_pos, ee_rot, self.kp, self.frame, self.gripper)
        return self.stage.reward(*args).float(), self.stage.done(*args).bool()

    def reset(self, seed: int | None = None):
        if seed is not None:
            self.gen.manual_seed(seed)
        self._reset_idx(torch.arange(self.num_envs))
        p, r = self.tcp()
        return self._obs(p, r), {"done": self._judge(p, r)[1]}

    def step(self, action: torch.Tensor):
        arm = ee_delta_to_joint(self.chain, self.q, action, self.delta)
        self.queue = torch.cat([arm[None], self.queue[:-1]], 0)
        arm = self.queue[self.latency, torch.arange(self.num_envs)]  # what reaches the drive now
        dq = self.beta * arm * self.delta + self.rho * self.dq
        q_new = torch.minimum(torch.maximum(self.q + dq, self.lower), self.upper)
        self.dq, self.q = q_new - self.q, q_new
        self.elapsed += 1
        p, r = self.tcp()
        reward, done = self._judge(p, r)
        obs = self._obs(p, r)
        terminated = torch.zeros(self.num_envs, dtype=torch.bool)  # the stage's reward runs to its budget
        truncated = self.elapsed >= self.stage.max_steps
        info = {"done": done}
        if truncated.any():
            idx = torch.nonzero(truncated)[:, 0]
            info.update(final_observation=obs.clone(), _final_info=truncated.clone(), final_done=done.clone(),
                        final_q=self.q.clone())
            self._reset_idx(idx)
            p, r = self.tcp()
            obs = self._obs(p, r)
        return obs, reward, terminated, truncated, info


def ik_starts(chain, lower, upper, rest, pos, rot, iters: int = 60) -> torch.Tensor:
    """Joint positions reaching TCP poses (pos [B, 3], rot [B, 3, 3]) from the rest pose, as near
    as IK gets (for tests and start pools)."""
    goal = homogeneous(rot.double(), pos.double())
    q, _, _ = solve_ik(chain, goal, rest.double().expand(len(pos), -1), lower, upper, iters=iters)
    return q.float()
