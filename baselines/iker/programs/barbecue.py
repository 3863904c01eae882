# ruff: noqa: F821
"""IKER-style reward program for RoboSeek-Barbecue-v1 (Kinova Gen3).

This file mimics the code IKER's VLM writes (Patel et al. 2025): per stage a Python reward over
keypoints, the end-effector pose and the gripper state. No VLM wrote it: it was written by hand,
once, from the task's description alone (a basting brush on the table, its head away from the
robot, its handle raised; skewers lying across a grill's rack along the robot's x; pick the brush
up top-down by its handle, coming down from high over it, lift it, and stroke its bristles a few
millimetres over the food, 5 cm either side of the food's middle along the sticks, in four passes
across them, back and forth; the bristles about 7 cm ahead of the hand along the brush and 2 cm
below it, their face about 9 mm under what the camera sees of them; the step table's names,
gripper modes and keypoint names), the way the VLM is asked to, and frozen
before any roboseek figure was seen. It is loaded by ``baselines.iker.program`` into a namespace
holding only ``torch`` and the names defined here.

Conventions as in ``drawer_placing.py``: ``kp[name]`` [N, 3] and ``frame[name]`` [N, 3, 3]
(columns x, y, z; z the approach), ``ee_pos`` [N, 3], ``ee_rot`` [N, 3, 3] (the TCP: z where the
fingers point, y the closing axis), ``gripper`` [N] (1 open, 0 closed); z up, the table at z = 0.
What is held moves rigidly with the hand: the brush is grasped with the TCP's x along it toward
its head, so the bristles are a fixed point in the TCP frame (``BRISTLES``), and the stroke's
rewards are written over that point. The food's keypoint frame points down with its x along the
sticks (the robot's x), the stroke's direction.

Revisions: 1, the first text.
"""

TASK = "RoboSeek-Barbecue-v1"

# keypoint name -> the task step whose keypoint it is
KEYPOINTS = {
    "brush": "grasp_brush",
    "food": "brush_skewers",
}

STAGES = [
    {"name": "brush_clear", "step": "grasp_brush", "gripper": "open", "observe": ["brush"], "max_steps": 100},
    {"name": "brush_pregrasp", "step": "grasp_brush", "gripper": "open", "observe": ["brush"], "max_steps": 80},
    {"name": "brush_grasp", "step": "grasp_brush", "gripper": "open", "end": "close", "observe": ["brush"],
     "max_steps": 50},
    {"name": "lift", "step": "brush_skewers", "gripper": "closed", "observe": ["brush"], "max_steps": 50},
    {"name": "over_food", "step": "brush_skewers", "gripper": "closed", "observe": ["food"], "max_steps": 120},
    {"name": "descend", "step": "brush_skewers", "gripper": "closed", "observe": ["food"], "max_steps": 50},
    {"name": "pass_1", "step": "brush_skewers", "gripper": "closed", "observe": ["food"], "max_steps": 60},
    {"name": "pass_2", "step": "brush_skewers", "gripper": "closed", "observe": ["food"], "max_steps": 60},
    {"name": "pass_3", "step": "brush_skewers", "gripper": "closed", "observe": ["food"], "max_steps": 60},
    {"name": "pass_4", "step": "brush_skewers", "gripper": "closed", "observe": ["food"], "max_steps": 60},
]

CLEAR_Z = 0.25  # m: the hand first comes over the brush this high (clear of the grill's wall)
BRISTLES = (0.07, 0.0, 0.0185)  # m, the TCP frame: the bristles' top, ahead along the brush and below the hand
FACE_OVER = 0.0085 + 0.003  # m: the bristles' top over the food's top (the head's depth, plus a 3 mm hover)
HALF_STROKE = 0.05  # m either side of the food's middle along the sticks
PASSES = (-0.027, -0.009, 0.009, 0.027)  # m across the sticks, one line per pass
DESCEND = 0.05  # m over the first pass's start before going down onto it
LIFT = 0.20  # m straight up with the brush


def up_like(p):
    return torch.zeros_like(p) + torch.tensor([0.0, 0.0, 1.0], dtype=p.dtype, device=p.device)


def unit(v):
    return v / torch.linalg.norm(v, dim=-1, keepdim=True).clamp(min=1e-9)


def kernel(d, scale=0.02):
    return 0.5 * (1.0 - torch.tanh(d / scale))


def down_cost(ee_rot, frame):
    """0 when the fingers point down along the frame's approach, the TCP's x along its x (one way:
    along the brush toward its head, along the sticks away from the robot)."""
    z = 1.0 - (ee_rot[..., :, 2] * frame[..., :, 2]).sum(-1)
    x = 1.0 - (ee_rot[..., :, 0] * frame[..., :, 0]).sum(-1)
    return z + x


def reach(ee_pos, ee_rot, target, frame, w_align=0.3):
    d = torch.linalg.norm(ee_pos - target, dim=-1)
    return -d - w_align * down_cost(ee_rot, frame) + kernel(d)


def reached(ee_pos, ee_rot, target, frame, tol=0.01, align_tol=0.05):
    d = torch.linalg.norm(ee_pos - target, dim=-1)
    return (d < tol) & (down_cost(ee_rot, frame) < align_tol)


# grasp_brush: high over the grasp first, then 8 cm over it, pointing down along the brush; onto it
# and close
def clear_point(kp):
    p = kp["brush"].clone()
    p[..., 2] = torch.clamp(p[..., 2], min=CLEAR_Z)
    return p


def over_brush(kp):
    return kp["brush"] + 0.08 * up_like(kp["brush"])


def reward_brush_clear(ee_pos, ee_rot, kp, frame, gripper):
    return reach(ee_pos, ee_rot, clear_point(kp), frame["brush"], w_align=0.2)


def done_brush_clear(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, clear_point(kp), frame["brush"], tol=0.03, align_tol=0.2)


def reward_brush_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach(ee_pos, ee_rot, over_brush(kp), frame["brush"])


def done_brush_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, over_brush(kp), frame["brush"], tol=0.02, align_tol=0.1)


def reward_brush_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach(ee_pos, ee_rot, kp["brush"], frame["brush"])


def done_brush_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, kp["brush"], frame["brush"], tol=0.008, align_tol=0.03)


# brush_skewers: the held brush up; the bristles over the first pass's start, down onto it; four
# passes along the sticks, alternating direction, each on its own line across them
def brush_up(kp):
    return kp["brush"] + LIFT * up_like(kp["brush"])


def reward_lift(ee_pos, ee_rot, kp, frame, gripper):
    return reach(ee_pos, ee_rot, brush_up(kp), frame["brush"], w_align=0.1) - (1.0 - gripper)


def done_lift(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - brush_up(kp), dim=-1) < 0.03


def bristles(ee_pos, ee_rot):
    """The held brush's bristles (their top), world."""
    b = torch.tensor(BRISTLES, dtype=ee_pos.dtype, device=ee_pos.device)
    return ee_pos + (ee_rot @ b)


def along(frame):
    return unit(frame[..., :, 0] * torch.tensor([1.0, 1.0, 0.0], dtype=frame.dtype, device=frame.device))


def across_sticks(frame):
    return unit(torch.linalg.cross(up_like(along(frame)), along(frame), dim=-1))


def pass_ends(kp, frame, k):
    """(start, end) of pass ``k`` (0-3) for the bristles' top: passes 0 and 2 go away from the
    robot along the sticks, 1 and 3 back."""
    mid = kp["food"] + FACE_OVER * up_like(kp["food"]) + PASSES[k] * across_sticks(frame["food"])
    a = HALF_STROKE * along(frame["food"])
    return (mid - a, mid + a) if k % 2 == 0 else (mid + a, mid - a)


def stroke_rot_cost(ee_rot, frame):
    """0 with the hand pointing down, its x along the sticks (the brush held along them)."""
    return down_cost(ee_rot, frame["food"])


def over_start(kp, frame):
    return pass_ends(kp, frame, 0)[0] + DESCEND * up_like(kp["food"])


def reward_over_food(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(bristles(ee_pos, ee_rot) - over_start(kp, frame), dim=-1)
    return -d - 0.3 * stroke_rot_cost(ee_rot, frame) + kernel(d) - (1.0 - gripper)


def done_over_food(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(bristles(ee_pos, ee_rot) - over_start(kp, frame), dim=-1)
    return (d < 0.015) & (stroke_rot_cost(ee_rot, frame) < 0.05)


def reward_descend(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(bristles(ee_pos, ee_rot) - pass_ends(kp, frame, 0)[0], dim=-1)
    return -d - 0.3 * stroke_rot_cost(ee_rot, frame) + kernel(d, 0.01) - (1.0 - gripper)


def done_descend(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(bristles(ee_pos, ee_rot) - pass_ends(kp, frame, 0)[0], dim=-1)
    return (d < 0.006) & (stroke_rot_cost(ee_rot, frame) < 0.03)


def pass_terms(ee_pos, ee_rot, kp, frame, k):
    """(m still to go along pass ``k``, m the bristles off its line: the height counts three
    times, the food is oiled only within a few millimetres)."""
    start, end = pass_ends(kp, frame, k)
    p = bristles(ee_pos, ee_rot)
    u = unit(end - start)
    t = ((p - start) * u).sum(-1).clamp(0.0, 2 * HALF_STROKE)
    foot = start + t[..., None] * u
    off = p - foot
    off_h = (off * up_like(off)).sum(-1).abs()
    off_xy = torch.linalg.norm(off - off_h[..., None] * up_like(off), dim=-1)
    return 2 * HALF_STROKE - t, off_xy + 3.0 * off_h


def pass_reward(ee_pos, ee_rot, kp, frame, gripper, k):
    to_go, off = pass_terms(ee_pos, ee_rot, kp, frame, k)
    return -to_go - 2.0 * off - 0.3 * stroke_rot_cost(ee_rot, frame) + kernel(to_go, 0.01) - (1.0 - gripper)


def pass_done(ee_pos, ee_rot, kp, frame, k):
    to_go, off = pass_terms(ee_pos, ee_rot, kp, frame, k)
    return (to_go < 0.006) & (off < 0.012)


def reward_pass_1(ee_pos, ee_rot, kp, frame, gripper):
    return pass_reward(ee_pos, ee_rot, kp, frame, gripper, 0)


def done_pass_1(ee_pos, ee_rot, kp, frame, gripper):
    return pass_done(ee_pos, ee_rot, kp, frame, 0)


def reward_pass_2(ee_pos, ee_rot, kp, frame, gripper):
    return pass_reward(ee_pos, ee_rot, kp, frame, gripper, 1)


def done_pass_2(ee_pos, ee_rot, kp, frame, gripper):
    return pass_done(ee_pos, ee_rot, kp, frame, 1)


def reward_pass_3(ee_pos, ee_rot, kp, frame, gripper):
    return pass_reward(ee_pos, ee_rot, kp, frame, gripper, 2)


def done_pass_3(ee_pos, ee_rot, kp, frame, gripper):
    return pass_done(ee_pos, ee_rot, kp, frame, 2)


def reward_pass_4(ee_pos, ee_rot, kp, frame, gripper):
    return pass_reward(ee_pos, ee_rot, kp, frame, gripper, 3)


def done_pass_4(ee_pos, ee_rot, kp, frame, gripper):
    return pass_done(ee_pos, ee_rot, kp, frame, 3)
