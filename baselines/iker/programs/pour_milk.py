# ruff: noqa: F821
"""IKER-style reward program for RoboSeek-PourMilk-v1 (Kinova Gen3).

This file mimics the code IKER's VLM writes (Patel et al. 2025): per stage a Python reward over
keypoints, the end-effector pose and the gripper state. No VLM wrote it: it was written by hand,
once, from the task's description alone (a cup of milk, about 7 cm across and 9 cm tall, and a
bowl beside it on the table; grasp the cup from its side, carry it upright over the bowl, tilt it
about its lip so that the milk runs into the bowl, hold, bring it upright again; the step table's
names, gripper modes and keypoint names), the way the VLM is asked to, and frozen
before any roboseek figure was seen. It is loaded by ``baselines.iker.program`` into a namespace holding only
``torch`` and the names defined here.

Conventions as in ``drawer_placing.py``: ``kp[name]`` [N, 3] and ``frame[name]`` [N, 3, 3]
(columns x, y, z; z the approach), ``ee_pos`` [N, 3], ``ee_rot`` [N, 3, 3] (the TCP: z where the
fingers point, y the closing axis), ``gripper`` [N] (1 open, 0 closed); z up, the table at z = 0.
What is held moves rigidly with the hand, so rewards of the held cup are written over the TCP: the
cup is grasped from its side with the TCP's x pointing down, so the cup's axis (its opening) is
the TCP's -x, and its lip on the bowl's side lies about 3.6 cm up that axis and 3.4 cm toward the
bowl from where it is held (60 % up the cup).

The pour is a turn of the hand about the lip: the hand's position follows the lip's circle while
the cup's axis turns from straight up toward the bowl, past the horizontal (``POUR_ANGLE``).

Revisions: 1, the first text.
"""

TASK = "RoboSeek-PourMilk-v1"

# keypoint name -> the task step whose keypoint it is
KEYPOINTS = {
    "cup": "grasp_cup",
    "bowl": "pour",
}

STAGES = [
    {"name": "cup_pregrasp", "step": "grasp_cup", "gripper": "open", "observe": ["cup"], "max_steps": 100},
    {"name": "cup_grasp", "step": "grasp_cup", "gripper": "open", "end": "close", "observe": ["cup"],
     "max_steps": 50},
    {"name": "lift", "step": "pour", "gripper": "closed", "observe": ["cup"], "max_steps": 40},
    {"name": "over_bowl", "step": "pour", "gripper": "closed", "observe": ["cup", "bowl"], "max_steps": 100},
    {"name": "tilt", "step": "pour", "gripper": "closed", "observe": ["cup", "bowl"], "max_steps": 80},
    {"name": "hold", "step": "pour", "gripper": "closed", "observe": ["cup", "bowl"], "max_steps": 20},
    {"name": "untilt", "step": "pour", "gripper": "closed", "observe": ["cup", "bowl"], "max_steps": 80},
]

POUR_ANGLE = 2.0  # rad the cup's axis turns from straight up toward the bowl (past the horizontal)
LIP_UP, LIP_OUT = 0.036, 0.034  # m: the lip from where the cup is held, up its axis and toward the bowl
START_BACK, START_UP = 0.08, 0.10  # m: the hand before the tilt, from the bowl's middle toward the cup and up


def up_like(p):
    return torch.zeros_like(p) + torch.tensor([0.0, 0.0, 1.0], dtype=p.dtype, device=p.device)


def unit(v):
    return v / torch.linalg.norm(v, dim=-1, keepdim=True).clamp(min=1e-9)


def level(v):
    return v * torch.tensor([1.0, 1.0, 0.0], dtype=v.dtype, device=v.device)


def approach(frame):
    return frame[..., :, 2]


def across(frame):
    return frame[..., :, 0]


def cup_axis(ee_rot):
    """The held cup's axis, toward its opening: the TCP's -x."""
    return -ee_rot[..., :, 0]


def to_bowl(kp):
    """From the cup toward the bowl, level."""
    return unit(level(kp["bowl"] - kp["cup"]))


def side_alignment_cost(ee_rot, frame):
    """0 when the fingers point along the cup's approach with the TCP's x down (the frame's x)."""
    z = 1.0 - (ee_rot[..., :, 2] * approach(frame)).sum(-1)
    x = 1.0 - (ee_rot[..., :, 0] * across(frame)).sum(-1)
    return z + x


def upright_cost(ee_rot):
    """0 when the held cup stands upright."""
    return 1.0 - (cup_axis(ee_rot) * up_like(ee_rot[..., :, 0])).sum(-1)


def kernel(d, scale=0.02):
    return 0.5 * (1.0 - torch.tanh(d / scale))


# grasp_cup: 8 cm back along the approach, level, the TCP's x down; then onto the cup and close
def pregrasp_cup(kp, frame):
    return kp["cup"] - 0.08 * approach(frame["cup"])


def reward_cup_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - pregrasp_cup(kp, frame), dim=-1)
    return -d - 0.3 * side_alignment_cost(ee_rot, frame["cup"]) + kernel(d)


def done_cup_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - pregrasp_cup(kp, frame), dim=-1)
    return (d < 0.02) & (side_alignment_cost(ee_rot, frame["cup"]) < 0.1)


def reward_cup_grasp(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - kp["cup"], dim=-1)
    return -d - 0.3 * side_alignment_cost(ee_rot, frame["cup"]) + kernel(d)


def done_cup_grasp(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - kp["cup"], dim=-1)
    return (d < 0.008) & (side_alignment_cost(ee_rot, frame["cup"]) < 0.03)


# pour: the held cup lifted 8 cm upright; carried over the bowl's near half, upright; turned about
# its lip toward the bowl; held there a second; upright again, rising
def lift_point(kp):
    return kp["cup"] + 0.08 * up_like(kp["cup"])


def reward_lift(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - lift_point(kp), dim=-1)
    return -d - 0.5 * upright_cost(ee_rot) + kernel(d) - (1.0 - gripper)


def done_lift(ee_pos, ee_rot, kp, frame, gripper):
    return (torch.linalg.norm(ee_pos - lift_point(kp), dim=-1) < 0.02) & (upright_cost(ee_rot) < 0.05)


def tilt_start(kp):
    """The hand before the tilt: the cup upright over the bowl's near half, its bottom clear of the rim."""
    return kp["bowl"] - START_BACK * to_bowl(kp) + START_UP * up_like(kp["bowl"])


def lip_pivot(kp):
    """Where the lip is with the hand at ``tilt_start``: the point the cup turns about."""
    return tilt_start(kp) + LIP_UP * up_like(kp["bowl"]) + LIP_OUT * to_bowl(kp)


def reward_over_bowl(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - tilt_start(kp), dim=-1)
    return -d - 0.5 * upright_cost(ee_rot) + kernel(d) - (1.0 - gripper)


def done_over_bowl(ee_pos, ee_rot, kp, frame, gripper):
    return (torch.linalg.norm(ee_pos - tilt_start(kp), dim=-1) < 0.015) & (upright_cost(ee_rot) < 0.03)


def turned_about(v, axis, angle):
    """The vectors ``v`` [N, 3] turned by ``angle`` [N] about ``axis`` [N, 3] (Rodrigues)."""
    c, s = torch.cos(angle)[..., None], torch.sin(angle)[..., None]
    return v * c + torch.linalg.cross(axis, v, dim=-1) * s + axis * (axis * v).sum(-1, keepdim=True) * (1.0 - c)


def tilt_axis(kp):
    """The turn that tips the cup's opening toward the bowl: about up x (cup -> bowl)."""
    return unit(torch.linalg.cross(up_like(kp["bowl"]), to_bowl(kp), dim=-1))


def tilt_angle(ee_rot):
    """rad the cup's axis stands off the vertical."""
    c = (cup_axis(ee_rot) * up_like(ee_rot[..., :, 0])).sum(-1)
    return torch.acos(c.clamp(-1.0, 1.0))


def on_circle(kp, angle):
    """The hand's position with the cup turned ``angle`` about the lip."""
    p = lip_pivot(kp)
    return p + turned_about(tilt_start(kp) - p, tilt_axis(kp), angle)


def tilt_terms(ee_pos, ee_rot, kp):
    """(rad still to turn, m off the lip's circle, the cup's axis off the turn toward the bowl)."""
    goal = torch.full_like(ee_pos[..., 0], POUR_ANGLE)
    angle = torch.minimum(tilt_angle(ee_rot), goal)
    want = turned_about(up_like(kp["bowl"]), tilt_axis(kp), angle)
    off_dir = 1.0 - (cup_axis(ee_rot) * want).sum(-1)
    off = torch.linalg.norm(ee_pos - on_circle(kp, angle), dim=-1)
    return goal - angle, off, off_dir


def reward_tilt(ee_pos, ee_rot, kp, frame, gripper):
    to_go, off, off_dir = tilt_terms(ee_pos, ee_rot, kp)
    return -0.5 * to_go - 2.0 * off - 0.5 * off_dir + kernel(to_go, 0.3) - (1.0 - gripper)


def done_tilt(ee_pos, ee_rot, kp, frame, gripper):
    to_go, off, off_dir = tilt_terms(ee_pos, ee_rot, kp)
    return (to_go < 0.1) & (off < 0.02) & (off_dir < 0.05)


def reward_hold(ee_pos, ee_rot, kp, frame, gripper):
    return reward_tilt(ee_pos, ee_rot, kp, frame, gripper)


def done_hold(ee_pos, ee_rot, kp, frame, gripper):
    """Never done: the hand holds the tilt for the stage's whole budget while the milk runs out."""
    return torch.zeros_like(ee_pos[..., 0], dtype=torch.bool)


def after_point(kp):
    return tilt_start(kp) + 0.04 * up_like(kp["bowl"])


def reward_untilt(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - after_point(kp), dim=-1)
    return -d - 0.5 * upright_cost(ee_rot) + kernel(d) - (1.0 - gripper)


def done_untilt(ee_pos, ee_rot, kp, frame, gripper):
    return (torch.linalg.norm(ee_pos - after_point(kp), dim=-1) < 0.02) & (upright_cost(ee_rot) < 0.05)
