# ruff: noqa: F821
"""IKER-style reward program for RoboSeek-MicrowavePlacing-v1 (AgileX Piper).

This file mimics the code IKER's VLM writes (Patel et al. 2025): per stage a Python reward over
keypoints, the end-effector pose and the gripper state. No VLM wrote it: it was written by hand,
once, from the task's description alone (a microwave facing the robot, its door hinged on its
left edge, the vertical handle bar about 29 cm from the hinge and 3 cm off the door, the door
about 33 cm wide: the task designer's nominal plan every method is given; pull the door by its
handle to about 0.75 rad, let go, come round its free edge and push it on past a right angle from
its inner side; grab the onigiri inside, back out, put it on the plate; the step table's names,
gripper modes and keypoint names), the way the VLM is asked to, and frozen
before any roboseek figure was seen. It is loaded by ``baselines.iker.program`` into a namespace holding only
``torch`` and the names defined here.

Conventions as in ``drawer_placing.py``: ``kp[name]`` [N, 3] and ``frame[name]`` [N, 3, 3]
(columns x, y, z; z the approach), ``ee_pos`` [N, 3], ``ee_rot`` [N, 3, 3] (the TCP: z where the
fingers point, y the closing axis), ``gripper`` [N] (1 open, 0 closed); z up, the table at z = 0.
The handle and the onigiri are grasped from their face (the rule ``front_across``: the approach
pitched down, the fingers closing level, the TCP's x the frame's x). The Piper's TCP lies on its
fingertips' plane, so a grasp goes ``GRASP_PAST`` past the keypoint. What is held moves rigidly
with the hand, so rewards of a held part are written over the TCP.

The door turns about its vertical hinge, so the pull follows the handle along that arc (as in
``oven_placing.py``); the push starts on the door's inner side, reached round its free edge
(out from the door, past the edge, in behind it), and ends on the step's derived keypoint.

Revisions: 1, the first text.
"""

TASK = "RoboSeek-MicrowavePlacing-v1"

# keypoint name -> the task step whose keypoint it is
KEYPOINTS = {
    "handle": "grasp_handle",
    "handle_open": "open_door",
    "push_end": "push_door",
    "onigiri": "grasp_onigiri",
    "plate": "place_onigiri",
}

STAGES = [
    {"name": "handle_pregrasp", "step": "grasp_handle", "gripper": "open", "observe": ["handle"], "max_steps": 100},
    {"name": "handle_grasp", "step": "grasp_handle", "gripper": "open", "end": "close", "observe": ["handle"],
     "max_steps": 50},
    {"name": "pull_along_arc", "step": "open_door", "gripper": "closed", "observe": ["handle", "handle_open"],
     "max_steps": 100},
    {"name": "handle_release", "step": "push_door", "gripper": "open", "observe": ["handle", "handle_open"],
     "max_steps": 40},
    {"name": "edge_out", "step": "push_door", "gripper": "closed", "observe": ["handle", "handle_open"],
     "max_steps": 60},
    {"name": "edge_in", "step": "push_door", "gripper": "closed", "observe": ["handle", "handle_open"],
     "max_steps": 60},
    {"name": "push", "step": "push_door", "gripper": "closed", "observe": ["handle", "push_end"], "max_steps": 100},
    {"name": "onigiri_pregrasp", "step": "grasp_onigiri", "gripper": "open", "observe": ["onigiri"],
     "max_steps": 120},
    {"name": "onigiri_grasp", "step": "grasp_onigiri", "gripper": "open", "end": "close", "observe": ["onigiri"],
     "max_steps": 60},
    {"name": "back_out", "step": "place_onigiri", "gripper": "closed", "observe": ["onigiri"], "max_steps": 50},
    {"name": "carry", "step": "place_onigiri", "gripper": "closed", "observe": ["plate"], "max_steps": 120},
    {"name": "lower", "step": "place_onigiri", "gripper": "closed", "end": "open", "observe": ["plate"],
     "max_steps": 50},
]

HINGE_BEHIND, HINGE_BESIDE = 0.03, 0.29  # m: the hinge from the handle, behind it and toward the hinged edge
DOOR_WIDTH = 0.33  # m from the hinge to the free edge
GRASP_PAST = 0.01  # m past the keypoint along the approach (the TCP on the fingertips' plane)
EDGE_OUT, EDGE_PAST, EDGE_IN = 0.04, 0.07, 0.07  # m: round the free edge (out from the outer face, past the edge, in behind it)
PUSH_HEIGHT = 0.04  # m above the handle where the hand goes round and pushes


def up_like(p):
    return torch.zeros_like(p) + torch.tensor([0.0, 0.0, 1.0], dtype=p.dtype, device=p.device)


def down_like(p):
    return -up_like(p)


def unit(v):
    return v / torch.linalg.norm(v, dim=-1, keepdim=True).clamp(min=1e-9)


def level(v):
    return v * torch.tensor([1.0, 1.0, 0.0], dtype=v.dtype, device=v.device)


def approach(frame):
    return frame[..., :, 2]


def across(frame):
    return frame[..., :, 0]


def face_alignment_cost(ee_rot, frame):
    """0 when the fingers point along the keypoint's approach with the TCP's x the frame's x."""
    z = 1.0 - (ee_rot[..., :, 2] * approach(frame)).sum(-1)
    x = 1.0 - (ee_rot[..., :, 0] * across(frame)).sum(-1)
    return z + x


def kernel(d, scale=0.02):
    return 0.5 * (1.0 - torch.tanh(d / scale))


def reach_reward(ee_pos, ee_rot, target, frame, w_align=0.3):
    d = torch.linalg.norm(ee_pos - target, dim=-1)
    return -d - w_align * face_alignment_cost(ee_rot, frame) + kernel(d)


def reached(ee_pos, ee_rot, target, frame, tol=0.01, align_tol=0.03):
    d = torch.linalg.norm(ee_pos - target, dim=-1)
    return (d < tol) & (face_alignment_cost(ee_rot, frame) < align_tol)


def reach_point_reward(ee_pos, target, ee_rot, w_down=0.2):
    """To a point, the fingers about pointing down (closed, pushing or carrying)."""
    d = torch.linalg.norm(ee_pos - target, dim=-1)
    down = 1.0 - (ee_rot[..., :, 2] * down_like(ee_pos)).sum(-1)
    return -d - w_down * down + kernel(d)


# grasp_handle: 8 cm back along its approach; then onto the bar and close
def pregrasp(kp, frame, name):
    return kp[name] - 0.08 * approach(frame[name])


def grasp_point(kp, frame, name):
    return kp[name] + GRASP_PAST * approach(frame[name])


def reward_handle_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, pregrasp(kp, frame, "handle"), frame["handle"])


def done_handle_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, pregrasp(kp, frame, "handle"), frame["handle"], tol=0.02, align_tol=0.1)


def reward_handle_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, grasp_point(kp, frame, "handle"), frame["handle"])


def done_handle_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, grasp_point(kp, frame, "handle"), frame["handle"], tol=0.008)


# open_door: the held handle turned about the vertical hinge, the free edge toward the robot
def into_door(frame):
    """The handle's approach, level: into the microwave."""
    return unit(level(approach(frame)))


def hinge_side(kp, frame):
    """Level, across the approach, toward the hinged (left) edge."""
    return unit(torch.linalg.cross(up_like(kp["handle"]), into_door(frame["handle"]), dim=-1))


def hinge(kp, frame):
    return kp["handle"] + HINGE_BEHIND * into_door(frame["handle"]) + HINGE_BESIDE * hinge_side(kp, frame)


def arc_axes(kp, frame):
    """(from the hinge toward the closed handle, level and unit; the level direction the handle
    turns toward first, toward the robot)."""
    a = unit(level(kp["handle"] - hinge(kp, frame)))
    t = -into_door(frame["handle"])
    return a, unit(t - (t * a).sum(-1, keepdim=True) * a)


def arc_angle(p, kp, frame):
    """rad the point ``p`` has turned about the hinge from the closed handle, the free edge toward
    the robot."""
    a, t = arc_axes(kp, frame)
    v = level(p - hinge(kp, frame))
    return torch.atan2((v * t).sum(-1), (v * a).sum(-1))


def turned(v, axis, angle):
    """The vectors ``v`` [N, 3] turned by ``angle`` [N] about ``axis`` [N, 3] (Rodrigues)."""
    c, s = torch.cos(angle)[..., None], torch.sin(angle)[..., None]
    return v * c + torch.linalg.cross(axis, v, dim=-1) * s + axis * (axis * v).sum(-1, keepdim=True) * (1.0 - c)


def hinge_axis(kp, frame):
    """The hinge's direction, the sense that turns the free edge toward the robot."""
    a, t = arc_axes(kp, frame)
    return unit(torch.linalg.cross(a, t, dim=-1))


def door_progress(ee_pos, kp, frame):
    """(the hand's turn so far, the turn the opened handle asks for), rad about the hinge."""
    return arc_angle(ee_pos, kp, frame), arc_angle(kp["handle_open"], kp, frame)


def arc_frame(kp, frame, angle):
    axis = hinge_axis(kp, frame)
    f = frame["handle"]
    return torch.stack([turned(f[..., :, i], axis, angle) for i in range(3)], -1)


def reward_pull_along_arc(ee_pos, ee_rot, kp, frame, gripper):
    turn, goal = door_progress(ee_pos, kp, frame)
    turn_c = torch.minimum(torch.maximum(turn, torch.zeros_like(turn)), goal)
    h = hinge(kp, frame)
    on_arc = h + turned(kp["handle"] - h, hinge_axis(kp, frame), turn_c)
    off_arc = torch.linalg.norm(ee_pos - on_arc, dim=-1)
    radius = torch.linalg.norm(level(kp["handle"] - h), dim=-1)
    to_go = (goal - turn_c) * radius
    align = face_alignment_cost(ee_rot, arc_frame(kp, frame, turn_c))
    return -to_go - 2.0 * off_arc - 0.3 * align + kernel(to_go) - (1.0 - gripper)


def done_pull_along_arc(ee_pos, ee_rot, kp, frame, gripper):
    turn, goal = door_progress(ee_pos, kp, frame)
    h = hinge(kp, frame)
    radius = torch.linalg.norm(level(kp["handle"] - h), dim=-1)
    off = (torch.linalg.norm(level(ee_pos - h), dim=-1) - radius).abs()
    return (turn >= goal - 0.05) & (off < 0.02)


# push_door: let go and back off the opened handle; out from the door, past its free edge; in
# behind it; then onto the push's end, pushing the door's inner face on
def door_dir(kp, frame):
    """Level, from the hinge along the opened door toward its free edge."""
    return unit(level(kp["handle_open"] - hinge(kp, frame)))


def door_out(kp, frame):
    """Level, out of the opened door's outer face (the robot's side of it)."""
    return unit(torch.linalg.cross(door_dir(kp, frame), up_like(kp["handle"]), dim=-1))


def release_point(kp, frame):
    return kp["handle_open"] - 0.06 * approach(frame["handle_open"])


def reward_handle_release(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - release_point(kp, frame), dim=-1)
    return -d + kernel(d)


def done_handle_release(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - release_point(kp, frame), dim=-1) < 0.02


def edge_point(kp, frame, out):
    h = hinge(kp, frame)
    z = (kp["handle"][..., 2] + PUSH_HEIGHT - h[..., 2])[..., None] * up_like(h)
    return h + (DOOR_WIDTH + EDGE_PAST) * door_dir(kp, frame) + out * door_out(kp, frame) + z


def reward_edge_out(ee_pos, ee_rot, kp, frame, gripper):
    return reach_point_reward(ee_pos, edge_point(kp, frame, EDGE_OUT), ee_rot)


def done_edge_out(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - edge_point(kp, frame, EDGE_OUT), dim=-1) < 0.02


def reward_edge_in(ee_pos, ee_rot, kp, frame, gripper):
    return reach_point_reward(ee_pos, edge_point(kp, frame, -EDGE_IN), ee_rot)


def done_edge_in(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - edge_point(kp, frame, -EDGE_IN), dim=-1) < 0.02


def reward_push(ee_pos, ee_rot, kp, frame, gripper):
    return reach_point_reward(ee_pos, kp["push_end"], ee_rot)


def done_push(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - kp["push_end"], dim=-1) < 0.015


# grasp_onigiri: 8 cm back along its approach; then onto it and close
def reward_onigiri_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, pregrasp(kp, frame, "onigiri"), frame["onigiri"])


def done_onigiri_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, pregrasp(kp, frame, "onigiri"), frame["onigiri"], tol=0.02, align_tol=0.1)


def reward_onigiri_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, grasp_point(kp, frame, "onigiri"), frame["onigiri"])


def done_onigiri_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, grasp_point(kp, frame, "onigiri"), frame["onigiri"], tol=0.008)


# place_onigiri: the held onigiri backed out of the cavity along the grasp's approach; carried
# 12 cm over the plate; lowered to 5 cm over it and let go
def back_point(kp, frame):
    return kp["onigiri"] - 0.13 * approach(frame["onigiri"])


def reward_back_out(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, back_point(kp, frame), frame["onigiri"], w_align=0.1) - (1.0 - gripper)


def done_back_out(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - back_point(kp, frame), dim=-1) < 0.03


def over_plate(kp, height):
    return kp["plate"] + height * up_like(kp["plate"])


def reward_carry(ee_pos, ee_rot, kp, frame, gripper):
    return reach_point_reward(ee_pos, over_plate(kp, 0.12), ee_rot, w_down=0.1) - (1.0 - gripper)


def done_carry(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - over_plate(kp, 0.12), dim=-1) < 0.03


def reward_lower(ee_pos, ee_rot, kp, frame, gripper):
    return reach_point_reward(ee_pos, over_plate(kp, 0.05), ee_rot, w_down=0.1) - (1.0 - gripper)


def done_lower(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - over_plate(kp, 0.05), dim=-1) < 0.015
