# ruff: noqa: F821
"""IKER-style reward program for RoboSeek-ScoopCereal-v1 (Kinova Gen3).

This file mimics the code IKER's VLM writes (Patel et al. 2025): per stage a Python reward over
keypoints, the end-effector pose and the gripper state. No VLM wrote it: it was written by hand,
once, from the task's description alone (a spoon on the table, its bowl away from the robot, its
grip raised; a cereal bowl about 17 cm across and 5 cm deep, full of cereal, and an empty bowl
beside it; pick the spoon up top-down by its grip, coming down from high over it; lift it; enter
the cereal 3.5 cm short of the bowl's middle along the line from the robot, the spoon tipped 45
degrees down, its tip just over the floor; drag it 6.5 cm on while it levels to 25 degrees; lift
it 12 cm tipped 10 degrees up; carry it high over the other bowl, down to 5 cm over its inside
point, roll it 95 degrees about its own axis, hold, roll it back; the spoon's bowl about 9 cm
ahead of the hand along the spoon and 2 cm below it, its tip 2.8 cm further on; a bowl's inside
point about 2.3 cm over its floor; the step table's names, gripper modes and keypoint names), the
way the VLM is asked to, and frozen before any roboseek figure was seen. It is loaded by
``baselines.iker.program`` into a namespace holding only ``torch`` and the names defined here.

Conventions as in ``drawer_placing.py``: ``kp[name]`` [N, 3] and ``frame[name]`` [N, 3, 3]
(columns x, y, z; z the approach), ``ee_pos`` [N, 3], ``ee_rot`` [N, 3, 3] (the TCP: z where the
fingers point, y the closing axis), ``gripper`` [N] (1 open, 0 closed); z up, the table at z = 0,
the robot's base at the origin. What is held moves rigidly with the hand: the spoon is grasped
with the TCP's x along it toward its bowl, so the spoon's bowl is a fixed point in the TCP frame
(``SPOON``) and the scoop's and the dump's rewards are written over that point.

Revisions: 1, the first text.
"""

TASK = "RoboSeek-ScoopCereal-v1"

# keypoint name -> the task step whose keypoint it is
KEYPOINTS = {
    "spoon": "grasp_spoon",
    "cereal": "scoop",
    "target": "dump",
}

STAGES = [
    {"name": "spoon_clear", "step": "grasp_spoon", "gripper": "open", "observe": ["spoon"], "max_steps": 100},
    {"name": "spoon_pregrasp", "step": "grasp_spoon", "gripper": "open", "observe": ["spoon"], "max_steps": 80},
    {"name": "spoon_grasp", "step": "grasp_spoon", "gripper": "open", "end": "close", "observe": ["spoon"],
     "max_steps": 50},
    {"name": "lift", "step": "scoop", "gripper": "closed", "observe": ["spoon"], "max_steps": 50},
    {"name": "over_entry", "step": "scoop", "gripper": "closed", "observe": ["cereal"], "max_steps": 100},
    {"name": "dip", "step": "scoop", "gripper": "closed", "observe": ["cereal"], "max_steps": 60},
    {"name": "drag", "step": "scoop", "gripper": "closed", "observe": ["cereal"], "max_steps": 60},
    {"name": "scoop_lift", "step": "scoop", "gripper": "closed", "observe": ["cereal"], "max_steps": 50},
    {"name": "carry", "step": "dump", "gripper": "closed", "observe": ["cereal", "target"], "max_steps": 100},
    {"name": "lower", "step": "dump", "gripper": "closed", "observe": ["cereal", "target"], "max_steps": 50},
    {"name": "roll", "step": "dump", "gripper": "closed", "observe": ["cereal", "target"], "max_steps": 80},
    {"name": "hold", "step": "dump", "gripper": "closed", "observe": ["cereal", "target"], "max_steps": 20},
    {"name": "unroll", "step": "dump", "gripper": "closed", "observe": ["cereal", "target"], "max_steps": 80},
]

CLEAR_Z = 0.20  # m: the hand first comes over the spoon this high
LIFT = 0.12  # m straight up with the spoon once grasped
SPOON = (0.09, 0.0, 0.0225)  # m, the TCP frame: the spoon's bowl, ahead along the spoon and below the hand
TIP = (0.028, 0.0045)  # m: the spoon's tip from its bowl point, ahead along it and under it
INSIDE_OVER_FLOOR = 0.023  # m: a bowl's inside point over its floor
SCOOP_BACK = 0.035  # m: the entry short of the cereal bowl's middle, toward the robot
DIP, LEVEL_TO, LIFT_TILT = 0.785, 0.436, -0.175  # rad tipped down: at the entry, at the drag's end, lifting
TIP_OVER_FLOOR = (0.007, 0.004)  # m: the tip over the floor at the entry and at the drag's end
DRAG = 0.065  # m along the heading
SCOOP_LIFT = 0.12  # m up after the drag
CARRY_Z = 0.16  # m: the spoon's bowl no lower than this between the bowls
DUMP_ABOVE = 0.05  # m: the spoon's bowl over the target bowl's inside point at the dump
DUMP_ROLL = 1.66  # rad (95 degrees) the spoon is rolled about its axis to let its load fall


def up_like(p):
    return torch.zeros_like(p) + torch.tensor([0.0, 0.0, 1.0], dtype=p.dtype, device=p.device)


def unit(v):
    return v / torch.linalg.norm(v, dim=-1, keepdim=True).clamp(min=1e-9)


def level(v):
    return v * torch.tensor([1.0, 1.0, 0.0], dtype=v.dtype, device=v.device)


def kernel(d, scale=0.02):
    return 0.5 * (1.0 - torch.tanh(d / scale))


def down_cost(ee_rot, frame):
    """0 when the fingers point down along the frame's approach, the TCP's x along its x (one way:
    along the spoon toward its bowl)."""
    z = 1.0 - (ee_rot[..., :, 2] * frame[..., :, 2]).sum(-1)
    x = 1.0 - (ee_rot[..., :, 0] * frame[..., :, 0]).sum(-1)
    return z + x


def reach(ee_pos, ee_rot, target, frame, w_align=0.3):
    d = torch.linalg.norm(ee_pos - target, dim=-1)
    return -d - w_align * down_cost(ee_rot, frame) + kernel(d)


def reached(ee_pos, ee_rot, target, frame, tol=0.01, align_tol=0.05):
    d = torch.linalg.norm(ee_pos - target, dim=-1)
    return (d < tol) & (down_cost(ee_rot, frame) < align_tol)


# grasp_spoon: high over the grip first, then 8 cm over it, pointing down along the spoon; onto it
# and close
def clear_point(kp):
    p = kp["spoon"].clone()
    p[..., 2] = torch.clamp(p[..., 2], min=CLEAR_Z)
    return p


def over_spoon(kp):
    return kp["spoon"] + 0.08 * up_like(kp["spoon"])


def reward_spoon_clear(ee_pos, ee_rot, kp, frame, gripper):
    return reach(ee_pos, ee_rot, clear_point(kp), frame["spoon"], w_align=0.2)


def done_spoon_clear(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, clear_point(kp), frame["spoon"], tol=0.03, align_tol=0.2)


def reward_spoon_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach(ee_pos, ee_rot, over_spoon(kp), frame["spoon"])


def done_spoon_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, over_spoon(kp), frame["spoon"], tol=0.02, align_tol=0.1)


def reward_spoon_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach(ee_pos, ee_rot, kp["spoon"], frame["spoon"])


def done_spoon_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, kp["spoon"], frame["spoon"], tol=0.008, align_tol=0.03)


# scoop: the held spoon up; its bowl over the entry, level, the spoon along the line from the
# robot; tipped down into the cereal at the entry; dragged on while it levels; lifted tipped up
def spoon_up(kp):
    return kp["spoon"] + LIFT * up_like(kp["spoon"])


def reward_lift(ee_pos, ee_rot, kp, frame, gripper):
    return reach(ee_pos, ee_rot, spoon_up(kp), frame["spoon"], w_align=0.1) - (1.0 - gripper)


def done_lift(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - spoon_up(kp), dim=-1) < 0.03


def spoon_bowl(ee_pos, ee_rot):
    """The held spoon's bowl point, world."""
    s = torch.tensor(SPOON, dtype=ee_pos.dtype, device=ee_pos.device)
    return ee_pos + (ee_rot @ s)


def heading(kp):
    """From the robot's base toward the cereal bowl, level."""
    return unit(level(kp["cereal"]))


def turned_about(v, axis, angle):
    """The vectors ``v`` [N, 3] turned by ``angle`` [N] about ``axis`` [N, 3] (Rodrigues)."""
    c, s = torch.cos(angle)[..., None], torch.sin(angle)[..., None]
    return v * c + torch.linalg.cross(axis, v, dim=-1) * s + axis * (axis * v).sum(-1, keepdim=True) * (1.0 - c)


def hand_rot(kp, tipped, rolled=None):
    """The hand [N, 3, 3]: pointing down, its x along the heading, tipped ``tipped`` rad (the
    spoon's tip down for positive) about the horizontal axis across the heading, then rolled
    ``rolled`` [N] rad about the heading."""
    h = heading(kp)
    axis = unit(torch.linalg.cross(up_like(h), h, dim=-1))
    a = torch.full_like(h[..., 0], float(tipped))
    x, z = turned_about(h, axis, a), turned_about(-up_like(h), axis, a)
    if rolled is not None:
        x, z = turned_about(x, h, rolled), turned_about(z, h, rolled)
    return torch.stack([x, torch.linalg.cross(z, x, dim=-1), z], -1)


def rot_cost(ee_rot, want):
    return (1.0 - (ee_rot[..., :, 0] * want[..., :, 0]).sum(-1)) + (1.0 - (ee_rot[..., :, 2] * want[..., :, 2]).sum(-1))


def bowl_over_tip(tipped):
    """m the spoon's bowl point lies over its tip, tipped ``tipped`` rad down."""
    t = torch.tensor(float(tipped))
    return TIP[0] * torch.sin(t) + TIP[1] * torch.cos(t)


def floor_z(kp):
    return kp["cereal"][..., 2] - INSIDE_OVER_FLOOR


def entry(kp):
    p = kp["cereal"] - SCOOP_BACK * heading(kp)
    return torch.cat([p[..., :2], (floor_z(kp) + bowl_over_tip(DIP) + TIP_OVER_FLOOR[0])[..., None]], -1)


def drag_end(kp):
    p = entry(kp) + DRAG * heading(kp)
    return torch.cat([p[..., :2], (floor_z(kp) + bowl_over_tip(LEVEL_TO) + TIP_OVER_FLOOR[1])[..., None]], -1)


def scoop_top(kp):
    return drag_end(kp) + SCOOP_LIFT * up_like(kp["cereal"])


def tool_reward(ee_pos, ee_rot, target, want, gripper, scale=0.02):
    d = torch.linalg.norm(spoon_bowl(ee_pos, ee_rot) - target, dim=-1)
    return -d - 0.5 * rot_cost(ee_rot, want) + kernel(d, scale) - (1.0 - gripper)


def tool_reached(ee_pos, ee_rot, target, want, tol, rot_tol):
    d = torch.linalg.norm(spoon_bowl(ee_pos, ee_rot) - target, dim=-1)
    return (d < tol) & (rot_cost(ee_rot, want) < rot_tol)


def over_entry(kp):
    return entry(kp) + 0.06 * up_like(kp["cereal"])


def reward_over_entry(ee_pos, ee_rot, kp, frame, gripper):
    return tool_reward(ee_pos, ee_rot, over_entry(kp), hand_rot(kp, 0.0), gripper)


def done_over_entry(ee_pos, ee_rot, kp, frame, gripper):
    return tool_reached(ee_pos, ee_rot, over_entry(kp), hand_rot(kp, 0.0), 0.015, 0.05)


def reward_dip(ee_pos, ee_rot, kp, frame, gripper):
    return tool_reward(ee_pos, ee_rot, entry(kp), hand_rot(kp, DIP), gripper, 0.01)


def done_dip(ee_pos, ee_rot, kp, frame, gripper):
    return tool_reached(ee_pos, ee_rot, entry(kp), hand_rot(kp, DIP), 0.008, 0.05)


def reward_drag(ee_pos, ee_rot, kp, frame, gripper):
    return tool_reward(ee_pos, ee_rot, drag_end(kp), hand_rot(kp, LEVEL_TO), gripper, 0.01)


def done_drag(ee_pos, ee_rot, kp, frame, gripper):
    return tool_reached(ee_pos, ee_rot, drag_end(kp), hand_rot(kp, LEVEL_TO), 0.008, 0.05)


def reward_scoop_lift(ee_pos, ee_rot, kp, frame, gripper):
    return tool_reward(ee_pos, ee_rot, scoop_top(kp), hand_rot(kp, LIFT_TILT), gripper)


def done_scoop_lift(ee_pos, ee_rot, kp, frame, gripper):
    return tool_reached(ee_pos, ee_rot, scoop_top(kp), hand_rot(kp, LIFT_TILT), 0.02, 0.05)


# dump: the spoon's bowl carried high over the target bowl, tipped up as it left the cereal; down to
# DUMP_ABOVE over its inside point; rolled about the heading; held; rolled back, higher
def dump_point(kp):
    return kp["target"] + DUMP_ABOVE * up_like(kp["target"])


def carry_point(kp):
    p = dump_point(kp).clone()
    p[..., 2] = torch.clamp(p[..., 2], min=CARRY_Z)
    return p


def reward_carry(ee_pos, ee_rot, kp, frame, gripper):
    return tool_reward(ee_pos, ee_rot, carry_point(kp), hand_rot(kp, LIFT_TILT), gripper)


def done_carry(ee_pos, ee_rot, kp, frame, gripper):
    return tool_reached(ee_pos, ee_rot, carry_point(kp), hand_rot(kp, LIFT_TILT), 0.02, 0.05)


def reward_lower(ee_pos, ee_rot, kp, frame, gripper):
    return tool_reward(ee_pos, ee_rot, dump_point(kp), hand_rot(kp, LIFT_TILT), gripper)


def done_lower(ee_pos, ee_rot, kp, frame, gripper):
    return tool_reached(ee_pos, ee_rot, dump_point(kp), hand_rot(kp, LIFT_TILT), 0.012, 0.05)


def roll_angle(ee_rot, kp):
    """rad the hand is rolled about the heading from the carry's orientation (its closing axis
    turned toward the table is positive)."""
    y0 = hand_rot(kp, LIFT_TILT)[..., :, 1]
    y = ee_rot[..., :, 1]
    down = -up_like(y0)
    return torch.atan2((y * down).sum(-1), (y * y0).sum(-1))


def roll_terms(ee_pos, ee_rot, kp):
    """(rad still to roll, m the spoon's bowl off the dump point, the hand off the roll)."""
    goal = torch.full_like(ee_pos[..., 0], DUMP_ROLL)
    angle = torch.minimum(torch.maximum(roll_angle(ee_rot, kp), torch.zeros_like(goal)), goal)
    off = torch.linalg.norm(spoon_bowl(ee_pos, ee_rot) - dump_point(kp), dim=-1)
    return goal - angle, off, rot_cost(ee_rot, hand_rot(kp, LIFT_TILT, angle))


def reward_roll(ee_pos, ee_rot, kp, frame, gripper):
    to_go, off, off_rot = roll_terms(ee_pos, ee_rot, kp)
    return -0.5 * to_go - 2.0 * off - 0.5 * off_rot + kernel(to_go, 0.3) - (1.0 - gripper)


def done_roll(ee_pos, ee_rot, kp, frame, gripper):
    to_go, off, off_rot = roll_terms(ee_pos, ee_rot, kp)
    return (to_go < 0.1) & (off < 0.02) & (off_rot < 0.05)


def reward_hold(ee_pos, ee_rot, kp, frame, gripper):
    return reward_roll(ee_pos, ee_rot, kp, frame, gripper)


def done_hold(ee_pos, ee_rot, kp, frame, gripper):
    """Never done: the spoon stays rolled for the stage's whole budget while its load falls."""
    return torch.zeros_like(ee_pos[..., 0], dtype=torch.bool)


def after_point(kp):
    return dump_point(kp) + 0.05 * up_like(kp["target"])


def reward_unroll(ee_pos, ee_rot, kp, frame, gripper):
    return tool_reward(ee_pos, ee_rot, after_point(kp), hand_rot(kp, LIFT_TILT), gripper)


def done_unroll(ee_pos, ee_rot, kp, frame, gripper):
    return tool_reached(ee_pos, ee_rot, after_point(kp), hand_rot(kp, LIFT_TILT), 0.02, 0.05)
