# ruff: noqa: F821
"""IKER-style reward program for RoboSeek-PourFood-v1 (Kinova Gen3).

This file mimics the code IKER's VLM writes (Patel et al. 2025): per stage a Python reward over
keypoints, the end-effector pose and the gripper state. No VLM wrote it: it was written by hand,
once, from the task's description alone (a pan with its lid on and food in it, its handle toward
the robot, a plate beside it; lift the lid off by its knob and set it down beside the pan, grasp the
pan top-down at the handle's root, carry it high, turn it so that it points across the line from
the robot to the plate, tip it forward about the hand, its far rim about 26 cm along the handle
from the hand, hold, tip it back; the step table's names, gripper modes, keypoint names and the
lid's set-down offset), the way the VLM is asked to, and frozen
before any roboseek figure was seen. It is loaded by ``baselines.iker.program`` into a namespace
holding only ``torch`` and the names defined here.

Conventions as in ``drawer_placing.py``: ``kp[name]`` [N, 3] and ``frame[name]`` [N, 3, 3]
(columns x, y, z; z the approach), ``ee_pos`` [N, 3], ``ee_rot`` [N, 3, 3] (the TCP: z where the
fingers point, y the closing axis), ``gripper`` [N] (1 open, 0 closed); z up, the table at z = 0.
What is held moves rigidly with the hand, so rewards of the held lid and pan are written over the
TCP: the pan is held top-down with the TCP's x along its handle toward the pan, so the pan's far
rim lies ``RIM`` along the TCP's x.

The pour is a turn of the hand about the TCP (the pivot): the TCP's x, level along the pour's
heading at the start, dips by ``POUR_ANGLE`` about the horizontal axis across the heading; the
start is placed so that the far rim, at the end of the tip, lies ``RIM_OVER_PLATE`` over the
plate's centre.

Revisions: 1, the first text.
"""

TASK = "RoboSeek-PourFood-v1"

# keypoint name -> the task step whose keypoint it is
KEYPOINTS = {
    "knob": "grasp_lid",
    "lid_rest": "remove_lid",
    "handle": "grasp_pan",
    "plate": "pour_food",
}

STAGES = [
    {"name": "lid_pregrasp", "step": "grasp_lid", "gripper": "open", "observe": ["knob"], "max_steps": 100},
    {"name": "lid_grasp", "step": "grasp_lid", "gripper": "open", "end": "close", "observe": ["knob"],
     "max_steps": 50},
    {"name": "lid_lift", "step": "remove_lid", "gripper": "closed", "observe": ["knob"], "max_steps": 50},
    {"name": "lid_carry", "step": "remove_lid", "gripper": "closed", "observe": ["lid_rest"], "max_steps": 80},
    {"name": "lid_lower", "step": "remove_lid", "gripper": "closed", "end": "open", "observe": ["lid_rest"],
     "max_steps": 50},
    {"name": "lid_retreat", "step": "grasp_pan", "gripper": "open", "observe": ["lid_rest"], "max_steps": 50},
    {"name": "pan_pregrasp", "step": "grasp_pan", "gripper": "open", "observe": ["handle"], "max_steps": 120},
    {"name": "pan_grasp", "step": "grasp_pan", "gripper": "open", "end": "close", "observe": ["handle"],
     "max_steps": 50},
    {"name": "pan_lift", "step": "pour_food", "gripper": "closed", "observe": ["handle"], "max_steps": 60},
    {"name": "to_pour", "step": "pour_food", "gripper": "closed", "observe": ["handle", "plate"], "max_steps": 120},
    {"name": "tip", "step": "pour_food", "gripper": "closed", "observe": ["plate"], "max_steps": 80},
    {"name": "hold", "step": "pour_food", "gripper": "closed", "observe": ["plate"], "max_steps": 20},
    {"name": "untip", "step": "pour_food", "gripper": "closed", "observe": ["plate"], "max_steps": 80},
]

RIM = 0.26  # m: the pan's far rim along the handle from where it is held (the TCP's x)
POUR_ANGLE = 1.31  # rad (75 degrees) the hand tips the pan forward, about the TCP
RIM_OVER_PLATE = 0.05  # m: the far rim over the plate's centre at the end of the tip
LIFT = 0.20  # m the pan goes straight up once grasped, before it turns and moves
LID_LIFT = 0.12  # m the lid goes straight up off the pan's rim


def up_like(p):
    return torch.zeros_like(p) + torch.tensor([0.0, 0.0, 1.0], dtype=p.dtype, device=p.device)


def unit(v):
    return v / torch.linalg.norm(v, dim=-1, keepdim=True).clamp(min=1e-9)


def level(v):
    return v * torch.tensor([1.0, 1.0, 0.0], dtype=v.dtype, device=v.device)


def kernel(d, scale=0.02):
    return 0.5 * (1.0 - torch.tanh(d / scale))


def down_cost(ee_rot, frame, one_way=False):
    """0 when the fingers point down along the keypoint's approach and close across it (the TCP's x
    along the frame's x; ``one_way``: that way only, the pan's handle toward the pan)."""
    z = 1.0 - (ee_rot[..., :, 2] * frame[..., :, 2]).sum(-1)
    c = (ee_rot[..., :, 0] * frame[..., :, 0]).sum(-1)
    return z + (1.0 - (c if one_way else c.abs()))


def reach(ee_pos, ee_rot, target, frame, one_way=False, w_align=0.3):
    d = torch.linalg.norm(ee_pos - target, dim=-1)
    return -d - w_align * down_cost(ee_rot, frame, one_way) + kernel(d)


def reached(ee_pos, ee_rot, target, frame, tol=0.01, align_tol=0.05, one_way=False):
    d = torch.linalg.norm(ee_pos - target, dim=-1)
    return (d < tol) & (down_cost(ee_rot, frame, one_way) < align_tol)


# grasp_lid: 8 cm over the knob, pointing down; onto it and close
def over_knob(kp):
    return kp["knob"] + 0.08 * up_like(kp["knob"])


def reward_lid_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach(ee_pos, ee_rot, over_knob(kp), frame["knob"])


def done_lid_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, over_knob(kp), frame["knob"], tol=0.02, align_tol=0.1)


def reward_lid_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach(ee_pos, ee_rot, kp["knob"], frame["knob"])


def done_lid_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, kp["knob"], frame["knob"], tol=0.008, align_tol=0.03)


# remove_lid: the held lid (at the TCP) straight up off the rim, over where it is set down, down
# onto the table there and let go
def lid_up(kp):
    return kp["knob"] + LID_LIFT * up_like(kp["knob"])


def over_rest(kp):
    return kp["lid_rest"] + LID_LIFT * up_like(kp["lid_rest"])


def reward_lid_lift(ee_pos, ee_rot, kp, frame, gripper):
    return reach(ee_pos, ee_rot, lid_up(kp), frame["knob"], w_align=0.1) - (1.0 - gripper)


def done_lid_lift(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - lid_up(kp), dim=-1) < 0.02


def reward_lid_carry(ee_pos, ee_rot, kp, frame, gripper):
    return reach(ee_pos, ee_rot, over_rest(kp), frame["lid_rest"]) - (1.0 - gripper)


def done_lid_carry(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, over_rest(kp), frame["lid_rest"], tol=0.02, align_tol=0.08)


def reward_lid_lower(ee_pos, ee_rot, kp, frame, gripper):
    return reach(ee_pos, ee_rot, kp["lid_rest"], frame["lid_rest"]) - (1.0 - gripper)


def done_lid_lower(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, kp["lid_rest"], frame["lid_rest"], tol=0.012, align_tol=0.08)


# grasp_pan: up off the let-go lid; 8 cm over the handle's root, pointing down, the TCP's x along
# the handle toward the pan; onto it and close
def reward_lid_retreat(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - over_rest(kp), dim=-1)
    return -d + kernel(d)


def done_lid_retreat(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - over_rest(kp), dim=-1) < 0.03


def over_handle(kp):
    return kp["handle"] + 0.08 * up_like(kp["handle"])


def reward_pan_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach(ee_pos, ee_rot, over_handle(kp), frame["handle"], one_way=True)


def done_pan_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, over_handle(kp), frame["handle"], tol=0.02, align_tol=0.1, one_way=True)


def reward_pan_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach(ee_pos, ee_rot, kp["handle"], frame["handle"], one_way=True)


def done_pan_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, kp["handle"], frame["handle"], tol=0.008, align_tol=0.03, one_way=True)


# pour_food: the held pan straight up; turned and carried to the pour's start, level; tipped about
# the TCP, its far side down; held there a second; level again
def pan_up(kp):
    return kp["handle"] + LIFT * up_like(kp["handle"])


def reward_pan_lift(ee_pos, ee_rot, kp, frame, gripper):
    return reach(ee_pos, ee_rot, pan_up(kp), frame["handle"], one_way=True, w_align=0.1) - (1.0 - gripper)


def done_pan_lift(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - pan_up(kp), dim=-1) < 0.03


def heading(kp):
    """The pour's heading, level: across the line from the robot's base (the origin) to the plate,
    counter-clockwise."""
    p = kp["plate"]
    return unit(torch.stack([-p[..., 1], p[..., 0], torch.zeros_like(p[..., 0])], -1))


def turned_about(v, axis, angle):
    """The vectors ``v`` [N, 3] turned by ``angle`` [N] about ``axis`` [N, 3] (Rodrigues)."""
    c, s = torch.cos(angle)[..., None], torch.sin(angle)[..., None]
    return v * c + torch.linalg.cross(axis, v, dim=-1) * s + axis * (axis * v).sum(-1, keepdim=True) * (1.0 - c)


def tip_axis(kp):
    """A positive turn about it takes the heading down (the far side goes down)."""
    return unit(torch.linalg.cross(up_like(kp["plate"]), heading(kp), dim=-1))


def pour_start(kp):
    """The TCP at the pour's start: the far rim, once tipped, ``RIM_OVER_PLATE`` over the plate."""
    c = torch.cos(torch.tensor(POUR_ANGLE))
    s = torch.sin(torch.tensor(POUR_ANGLE))
    return kp["plate"] - RIM * c * heading(kp) + (RIM_OVER_PLATE + RIM * s) * up_like(kp["plate"])


def pour_rot(kp, angle):
    """The hand's orientation tipped ``angle`` [N]: pointing down, its x along the heading, turned
    about ``tip_axis``."""
    h, axis = heading(kp), tip_axis(kp)
    down = -up_like(h)
    x, z = turned_about(h, axis, angle), turned_about(down, axis, angle)
    return torch.stack([x, torch.linalg.cross(z, x, dim=-1), z], -1)


def rot_cost(ee_rot, want):
    return (1.0 - (ee_rot[..., :, 0] * want[..., :, 0]).sum(-1)) + (1.0 - (ee_rot[..., :, 2] * want[..., :, 2]).sum(-1))


def level_rot(kp):
    return pour_rot(kp, torch.zeros_like(kp["plate"][..., 0]))


def reward_to_pour(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - pour_start(kp), dim=-1)
    return -d - 0.3 * rot_cost(ee_rot, level_rot(kp)) + kernel(d) - (1.0 - gripper)


def done_to_pour(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - pour_start(kp), dim=-1)
    return (d < 0.015) & (rot_cost(ee_rot, level_rot(kp)) < 0.05)


def tip_angle(ee_rot):
    """rad the TCP's x (the handle toward the rim) points below the horizontal."""
    return torch.asin((-ee_rot[..., 2, 0]).clamp(-1.0, 1.0))


def tip_terms(ee_pos, ee_rot, kp):
    """(rad still to tip, m the TCP off the pivot, the hand off the tip about the heading's axis)."""
    goal = torch.full_like(ee_pos[..., 0], POUR_ANGLE)
    angle = torch.minimum(torch.maximum(tip_angle(ee_rot), torch.zeros_like(goal)), goal)
    off = torch.linalg.norm(ee_pos - pour_start(kp), dim=-1)
    return goal - angle, off, rot_cost(ee_rot, pour_rot(kp, angle))


def reward_tip(ee_pos, ee_rot, kp, frame, gripper):
    to_go, off, off_rot = tip_terms(ee_pos, ee_rot, kp)
    return -0.5 * to_go - 2.0 * off - 0.5 * off_rot + kernel(to_go, 0.3) - (1.0 - gripper)


def done_tip(ee_pos, ee_rot, kp, frame, gripper):
    to_go, off, off_rot = tip_terms(ee_pos, ee_rot, kp)
    return (to_go < 0.1) & (off < 0.02) & (off_rot < 0.05)


def reward_hold(ee_pos, ee_rot, kp, frame, gripper):
    return reward_tip(ee_pos, ee_rot, kp, frame, gripper)


def done_hold(ee_pos, ee_rot, kp, frame, gripper):
    """Never done: the hand holds the tip for the stage's whole budget while the food slides off."""
    return torch.zeros_like(ee_pos[..., 0], dtype=torch.bool)


def reward_untip(ee_pos, ee_rot, kp, frame, gripper):
    return reward_to_pour(ee_pos, ee_rot, kp, frame, gripper)


def done_untip(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - pour_start(kp), dim=-1)
    return (d < 0.02) & (rot_cost(ee_rot, level_rot(kp)) < 0.05)
