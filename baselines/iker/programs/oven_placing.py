# ruff: noqa: F821
"""IKER-style reward program for RoboSeek-OvenPlacing-v1 (Kinova Gen3).

This file mimics the code IKER's VLM writes (Patel et al. 2025): per stage a Python reward over
keypoints, the end-effector pose and the gripper state. No VLM wrote it: it was written by hand,
once, from the task's description alone (a toaster oven facing the robot, its door hinged at the
bottom with the handle bar near its top, about 20 cm above the hinge and 3 cm in front of the
door: the task designer's nominal plan every method is given; pull the door about 0.4 rad along
its arc and its weight takes it open; the bread from the table into the oven, about 10 cm behind
the front face; the step table's names, gripper modes and keypoint names), the way the VLM is
asked to, and frozen before any roboseek figure was seen. It is loaded by
``baselines.iker.program`` into a namespace holding only ``torch`` and the names defined here.

Conventions as in ``drawer_placing.py``: ``kp[name]`` [N, 3] and ``frame[name]`` [N, 3, 3]
(columns x, y, z; z the approach), ``ee_pos`` [N, 3], ``ee_rot`` [N, 3, 3] (the TCP: z where the
fingers point, y the closing axis), ``gripper`` [N] (1 open, 0 closed); z up, the table at z = 0.
What is held moves rigidly with the hand, so rewards of a held part are written over the TCP.

The door is the new motion: it turns about its hinge, so the pull's reward follows the handle
along that arc (the hand's angle about the hinge, from the perceived closed handle to the opened
handle's keypoint, while it keeps the handle's radius and turns with the door), not a straight
line to the opened handle. The bread is placed relative to the perceived handle (the oven's
front), not the ``inside`` keypoint: at the placing the held bread and the hand are between the
camera and the cavity.

Revisions: 1, the first text.
"""

TASK = "RoboSeek-OvenPlacing-v1"

# keypoint name -> the task step whose keypoint it is
KEYPOINTS = {
    "handle": "grasp_handle",
    "handle_open": "open_door",
    "bread": "grasp_bread",
}

STAGES = [
    {"name": "handle_pregrasp", "step": "grasp_handle", "gripper": "open", "observe": ["handle"], "max_steps": 100},
    {"name": "handle_grasp", "step": "grasp_handle", "gripper": "open", "end": "close", "observe": ["handle"],
     "max_steps": 50},
    {"name": "pull_along_arc", "step": "open_door", "gripper": "closed", "observe": ["handle", "handle_open"],
     "max_steps": 80},
    {"name": "handle_release", "step": "grasp_bread", "gripper": "open", "observe": ["handle_open"], "max_steps": 50},
    {"name": "bread_pregrasp", "step": "grasp_bread", "gripper": "open", "observe": ["bread"], "max_steps": 120},
    {"name": "bread_grasp", "step": "grasp_bread", "gripper": "open", "end": "close", "observe": ["bread"],
     "max_steps": 50},
    {"name": "lift", "step": "place_bread", "gripper": "closed", "observe": ["bread"], "max_steps": 50},
    {"name": "to_mouth", "step": "place_bread", "gripper": "closed", "observe": ["handle"], "max_steps": 120},
    {"name": "insert", "step": "place_bread", "gripper": "closed", "end": "open", "observe": ["handle"],
     "max_steps": 60},
]

HINGE_BELOW = 0.20  # m the hinge lies below the handle
HINGE_BEHIND = 0.03  # m behind it (the bar's standoff from the door)
LEAN = 0.8  # rad the bread goes in leaning from straight down into the oven


def up_like(p):
    return torch.zeros_like(p) + torch.tensor([0.0, 0.0, 1.0], dtype=p.dtype, device=p.device)


def approach(frame):
    return frame[..., :, 2]


def across(frame):
    return frame[..., :, 0]


def unit(v):
    return v / torch.linalg.norm(v, dim=-1, keepdim=True).clamp(min=1e-9)


def into_oven(frame):
    """The handle's approach, level: into the oven, away from the robot."""
    a = approach(frame) * torch.tensor([1.0, 1.0, 0.0], dtype=frame.dtype, device=frame.device)
    return unit(a)


def alignment_cost(ee_rot, frame):
    z = 1.0 - (ee_rot[..., :, 2] * approach(frame)).sum(-1)
    x = 1.0 - (ee_rot[..., :, 0] * across(frame)).sum(-1).abs()
    return z + x


def upright_alignment_cost(ee_rot, frame):
    z = 1.0 - (ee_rot[..., :, 2] * approach(frame)).sum(-1)
    x = 1.0 - (ee_rot[..., :, 0] * across(frame)).sum(-1)
    return z + x


def reach_reward(ee_pos, ee_rot, target, frame, w_align=0.3, upright=False):
    d = torch.linalg.norm(ee_pos - target, dim=-1)
    cost = upright_alignment_cost(ee_rot, frame) if upright else alignment_cost(ee_rot, frame)
    return -d - w_align * cost + 0.5 * (1.0 - torch.tanh(d / 0.02))


def reached(ee_pos, ee_rot, target, frame, tol=0.01, align_tol=0.03, upright=False):
    d = torch.linalg.norm(ee_pos - target, dim=-1)
    cost = upright_alignment_cost(ee_rot, frame) if upright else alignment_cost(ee_rot, frame)
    return (d < tol) & (cost < align_tol)


# grasp_handle: 8 cm back along the handle's approach, upright; then onto it and close
def pregrasp_handle(kp, frame):
    return kp["handle"] - 0.08 * approach(frame["handle"])


def reward_handle_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, pregrasp_handle(kp, frame), frame["handle"], upright=True)


def done_handle_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, pregrasp_handle(kp, frame), frame["handle"], tol=0.02, align_tol=0.1, upright=True)


def reward_handle_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, kp["handle"], frame["handle"], upright=True)


def done_handle_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, kp["handle"], frame["handle"], tol=0.008, upright=True)


# open_door: the held handle (at the TCP) turned about the bottom hinge, along the door's arc
def hinge(kp, frame):
    return kp["handle"] + HINGE_BEHIND * into_oven(frame["handle"]) - HINGE_BELOW * up_like(kp["handle"])


def hinge_axis(kp, frame):
    """The hinge's direction, the sense that turns the door's top toward the robot."""
    return unit(torch.linalg.cross(up_like(kp["handle"]), -into_oven(frame["handle"]), dim=-1))


def arc_angle(p, kp, frame):
    """rad the point ``p`` has turned about the hinge from straight above it, toward the robot."""
    v = p - hinge(kp, frame)
    return torch.atan2((v * -into_oven(frame["handle"])).sum(-1), (v * up_like(p)).sum(-1))


def turned(v, axis, angle):
    """The vectors ``v`` [N, 3] turned by ``angle`` [N] about ``axis`` [N, 3] (Rodrigues)."""
    c, s = torch.cos(angle)[..., None], torch.sin(angle)[..., None]
    return v * c + torch.linalg.cross(axis, v, dim=-1) * s + axis * (axis * v).sum(-1, keepdim=True) * (1.0 - c)


def door_progress(ee_pos, kp, frame):
    """(the hand's turn so far, the turn the opened handle asks for), rad about the hinge."""
    a0 = arc_angle(kp["handle"], kp, frame)
    return arc_angle(ee_pos, kp, frame) - a0, arc_angle(kp["handle_open"], kp, frame) - a0


def arc_frame(kp, frame, angle):
    """The handle grasp's frame turned with the door by ``angle``."""
    axis = hinge_axis(kp, frame)
    f = frame["handle"]
    cols = [turned(f[..., :, i], axis, angle) for i in range(3)]
    return torch.stack(cols, -1)


def reward_pull_along_arc(ee_pos, ee_rot, kp, frame, gripper):
    turn, goal = door_progress(ee_pos, kp, frame)
    turn_c = torch.minimum(torch.maximum(turn, torch.zeros_like(turn)), goal)
    h = hinge(kp, frame)
    radius = torch.linalg.norm(kp["handle"] - h, dim=-1)
    on_arc = h + turned(kp["handle"] - h, hinge_axis(kp, frame), turn_c)
    off_arc = torch.linalg.norm(ee_pos - on_arc, dim=-1)
    to_go = (goal - turn_c) * radius
    align = upright_alignment_cost(ee_rot, arc_frame(kp, frame, turn_c))
    return -to_go - 2.0 * off_arc - 0.3 * align + 0.5 * (1.0 - torch.tanh(to_go / 0.02)) - (1.0 - gripper)


def done_pull_along_arc(ee_pos, ee_rot, kp, frame, gripper):
    turn, goal = door_progress(ee_pos, kp, frame)
    h = hinge(kp, frame)
    radius = torch.linalg.norm(kp["handle"] - h, dim=-1)
    off = (torch.linalg.norm(ee_pos - h, dim=-1) - radius).abs()
    return (turn >= goal - 0.03) & (off < 0.02)


# grasp_bread: let go of the handle, back off and rise (the door falls away); above the bread
# pointing down; onto it and close
def release_point(kp, frame):
    p = kp["handle_open"]
    return p - 0.06 * into_oven(frame["handle_open"]) + 0.12 * up_like(p)


def reward_handle_release(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - release_point(kp, frame), dim=-1)
    return -d + 0.5 * (1.0 - torch.tanh(d / 0.02))


def done_handle_release(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - release_point(kp, frame), dim=-1) < 0.02


def above_bread(kp):
    return kp["bread"] + 0.08 * up_like(kp["bread"])


def reward_bread_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, above_bread(kp), frame["bread"])


def done_bread_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, above_bread(kp), frame["bread"], tol=0.02, align_tol=0.1)


def reward_bread_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, kp["bread"], frame["bread"])


def done_bread_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, kp["bread"], frame["bread"], tol=0.008)


# place_bread: the held bread (at the TCP) up, before the oven's mouth over the opened door,
# leaning into the oven, then in, 10 cm behind the front face, and let go
def lift_point(kp):
    return kp["bread"] + 0.15 * up_like(kp["bread"])


def reward_lift(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, lift_point(kp), frame["bread"], w_align=0.1) - (1.0 - gripper)


def done_lift(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - lift_point(kp), dim=-1) < 0.03


def place_frame(kp, frame):
    """Pointing down and into the oven, leaning ``LEAN`` from straight down; the bread's length (the
    TCP's x) toward the oven's back, the fingers closing level."""
    a, u = into_oven(frame["handle"]), up_like(kp["handle"])
    c = torch.cos(torch.tensor(LEAN))
    s = torch.sin(torch.tensor(LEAN))
    z = a * s - u * c
    x = a * c + u * s
    return torch.stack([x, torch.linalg.cross(z, x, dim=-1), z], -1)


def mouth_point(kp, frame):
    return kp["handle"] - 0.10 * into_oven(frame["handle"]) - 0.09 * up_like(kp["handle"])


def inside_point(kp, frame):
    return kp["handle"] + (HINGE_BEHIND + 0.10) * into_oven(frame["handle"]) - 0.12 * up_like(kp["handle"])


def reward_to_mouth(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, mouth_point(kp, frame), place_frame(kp, frame)) - (1.0 - gripper)


def done_to_mouth(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, mouth_point(kp, frame), place_frame(kp, frame), tol=0.02, align_tol=0.1)


def reward_insert(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, inside_point(kp, frame), place_frame(kp, frame)) - (1.0 - gripper)


def done_insert(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, inside_point(kp, frame), place_frame(kp, frame), tol=0.015, align_tol=0.1)
