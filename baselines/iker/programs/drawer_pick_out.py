# ruff: noqa: F821
"""IKER-style reward program for RoboSeek-DrawerPickOut-v1 (AgileX Piper).

This file mimics the code IKER's VLM writes (Patel et al. 2025): per stage a Python reward over
keypoints, the end-effector pose and the gripper state. No VLM wrote it: it was written by hand,
once, from the task's description alone (a cabinet in front of the Piper, its drawer's handle a
bar approached pitched down; pull the drawer straight out about 22 cm; a banana lying along the
drawer inside it, grasped from above leaning about 0.5 rad away from the robot, the fingers
closing level across it, in the one half-turn about the approach the Piper reaches (its closing
axis is up x the lean's direction); back off 3 cm along the pull after letting go of the handle,
rise 12 cm, come over the front panel no lower than 22 cm; lift the banana straight up to 25 cm,
let it go 6 cm over the plate beside the cabinet; the Piper's TCP lies on its fingertips' plane,
so a bar is grasped 1.6 cm past it; the step table's names, gripper modes and keypoint names),
the way the VLM is asked to, and frozen before any roboseek figure was seen. It is loaded by
``baselines.iker.program`` into a namespace holding only ``torch`` and the names defined here.

Conventions as in ``drawer_placing.py``: ``kp[name]`` [N, 3] and ``frame[name]`` [N, 3, 3]
(columns x, y, z; z the approach), ``ee_pos`` [N, 3], ``ee_rot`` [N, 3, 3] (the TCP: z where the
fingers point, y the closing axis), ``gripper`` [N] (1 open, 0 closed); z up, the table at z = 0,
the robot's base at the origin. What is held moves rigidly with the hand, so rewards of the held
handle and banana are written over the TCP. ``handle_open`` (derived) is where the TCP is with
the drawer pulled open.

Revisions: 1, the first text.
"""

TASK = "RoboSeek-DrawerPickOut-v1"

# keypoint name -> the task step whose keypoint it is
KEYPOINTS = {
    "handle": "grasp_handle",
    "handle_open": "open_drawer",
    "banana": "grasp_item",
    "plate": "place_item",
}

STAGES = [
    {"name": "handle_pregrasp", "step": "grasp_handle", "gripper": "open", "observe": ["handle"], "max_steps": 100},
    {"name": "handle_grasp", "step": "grasp_handle", "gripper": "open", "end": "close", "observe": ["handle"],
     "max_steps": 50},
    {"name": "pull", "step": "open_drawer", "gripper": "closed", "observe": ["handle_open"], "max_steps": 80},
    {"name": "handle_release", "step": "grasp_item", "gripper": "open", "observe": ["handle_open"], "max_steps": 50},
    {"name": "over_panel", "step": "grasp_item", "gripper": "open", "observe": ["handle_open", "banana"],
     "max_steps": 100},
    {"name": "banana_pregrasp", "step": "grasp_item", "gripper": "open", "observe": ["banana"], "max_steps": 80},
    {"name": "banana_grasp", "step": "grasp_item", "gripper": "open", "end": "close", "observe": ["banana"],
     "max_steps": 50},
    {"name": "lift", "step": "place_item", "gripper": "closed", "observe": ["banana"], "max_steps": 50},
    {"name": "over_plate", "step": "place_item", "gripper": "closed", "observe": ["plate"], "max_steps": 120},
    {"name": "lower", "step": "place_item", "gripper": "closed", "end": "open", "observe": ["plate"],
     "max_steps": 50},
]

HANDLE_DEPTH = 0.016  # m past the bar along the approach (the TCP on the fingertips' plane)
BANANA_DEPTH = -0.005  # m: the banana's grasp this far short of its keypoint along the approach
LEAN = 0.5  # rad the item grasp's approach leans from straight down away from the robot
RETREAT, RETREAT_RISE = 0.03, 0.12  # m back along the pull, then up, after letting go of the handle
PANEL_CLEAR = 0.22  # m: the TCP no lower than this over the front panel
BACKOFF = 0.06  # m back along the leaning approach before going onto the banana
LIFT_TO = 0.25  # m: the TCP's height the banana is lifted to
OVER_PLATE, RELEASE = 0.10, 0.06  # m over the plate's centre: coming over it, letting go


def up_like(p):
    return torch.zeros_like(p) + torch.tensor([0.0, 0.0, 1.0], dtype=p.dtype, device=p.device)


def unit(v):
    return v / torch.linalg.norm(v, dim=-1, keepdim=True).clamp(min=1e-9)


def level(v):
    return v * torch.tensor([1.0, 1.0, 0.0], dtype=v.dtype, device=v.device)


def approach(frame):
    return frame[..., :, 2]


def kernel(d, scale=0.02):
    return 0.5 * (1.0 - torch.tanh(d / scale))


def upright_cost(ee_rot, frame):
    """0 when the fingers point along the handle's approach with the TCP's x along the frame's x
    (one way: the TCP's y up and in, as the task's front says)."""
    z = 1.0 - (ee_rot[..., :, 2] * approach(frame)).sum(-1)
    x = 1.0 - (ee_rot[..., :, 0] * frame[..., :, 0]).sum(-1)
    return z + x


def lean_rot(direction):
    """The leaning grasp's orientation [N, 3, 3] for a lean ``direction`` (level, away from the
    robot): the approach ``LEAN`` from straight down toward it, the closing axis up x it."""
    d = unit(level(direction))
    up = up_like(d)
    c = torch.cos(torch.tensor(LEAN))
    s = torch.sin(torch.tensor(LEAN))
    z = s * d - c * up
    y = torch.linalg.cross(up, d, dim=-1)
    return torch.stack([torch.linalg.cross(y, z, dim=-1), y, z], -1)


def banana_lean(kp, frame):
    """Along the banana (its frame's x), the sense away from the robot's base."""
    a = level(frame["banana"][..., :, 0])
    away = ((a * level(kp["banana"])).sum(-1, keepdim=True) < 0).float()
    return a * (1.0 - 2.0 * away)


def rot_cost(ee_rot, want):
    z = 1.0 - (ee_rot[..., :, 2] * want[..., :, 2]).sum(-1)
    y = 1.0 - (ee_rot[..., :, 1] * want[..., :, 1]).sum(-1)
    return z + y


def reach_rot(ee_pos, ee_rot, target, want, w_align=0.3):
    d = torch.linalg.norm(ee_pos - target, dim=-1)
    return -d - w_align * rot_cost(ee_rot, want) + kernel(d)


def reached_rot(ee_pos, ee_rot, target, want, tol=0.01, align_tol=0.05):
    d = torch.linalg.norm(ee_pos - target, dim=-1)
    return (d < tol) & (rot_cost(ee_rot, want) < align_tol)


# grasp_handle: 8 cm back along the handle's pitched approach, upright; onto it, 1.6 cm past the
# bar, and close
def pregrasp_handle(kp, frame):
    return kp["handle"] - 0.08 * approach(frame["handle"])


def handle_grasp_point(kp, frame):
    return kp["handle"] + HANDLE_DEPTH * approach(frame["handle"])


def reward_handle_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - pregrasp_handle(kp, frame), dim=-1)
    return -d - 0.3 * upright_cost(ee_rot, frame["handle"]) + kernel(d)


def done_handle_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - pregrasp_handle(kp, frame), dim=-1)
    return (d < 0.02) & (upright_cost(ee_rot, frame["handle"]) < 0.1)


def reward_handle_grasp(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - handle_grasp_point(kp, frame), dim=-1)
    return -d - 0.3 * upright_cost(ee_rot, frame["handle"]) + kernel(d)


def done_handle_grasp(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - handle_grasp_point(kp, frame), dim=-1)
    return (d < 0.008) & (upright_cost(ee_rot, frame["handle"]) < 0.03)


# open_drawer: the held handle (at the TCP) straight out to where the drawer is open, the hand
# keeping the grasp's orientation
def pull_terms(ee_pos, kp):
    """(m still to pull, m off the pull's line from the closed to the opened handle)."""
    start, end = kp["handle"], kp["handle_open"]
    u = unit(end - start)
    length = torch.linalg.norm(end - start, dim=-1)
    t = torch.minimum(((ee_pos - start) * u).sum(-1).clamp(min=0.0), length)
    off = torch.linalg.norm(ee_pos - (start + t[..., None] * u), dim=-1)
    return length - t, off


def reward_pull(ee_pos, ee_rot, kp, frame, gripper):
    to_go, off = pull_terms(ee_pos, kp)
    d = torch.linalg.norm(ee_pos - kp["handle_open"], dim=-1)
    return (-to_go - 2.0 * off - 0.3 * upright_cost(ee_rot, frame["handle_open"]) + kernel(d)
            - (1.0 - gripper))


def done_pull(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - kp["handle_open"], dim=-1)
    return (d < 0.015) & (upright_cost(ee_rot, frame["handle_open"]) < 0.1)


# grasp_item: let go, back along the pull and up; over the front panel to above the banana,
# leaning; back off along the leaning approach; onto the banana and close
def release_point(kp, frame):
    back = unit(level(kp["handle"] - kp["handle_open"]))  # the pull's direction: toward the robot
    return kp["handle_open"] + RETREAT * back + RETREAT_RISE * up_like(back)


def reward_handle_release(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - release_point(kp, frame), dim=-1)
    return -d + kernel(d)


def done_handle_release(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - release_point(kp, frame), dim=-1) < 0.02


def banana_rot(kp, frame):
    return lean_rot(banana_lean(kp, frame))


def banana_grasp_point(kp, frame):
    return kp["banana"] + BANANA_DEPTH * banana_rot(kp, frame)[..., :, 2]


def banana_backoff(kp, frame):
    return banana_grasp_point(kp, frame) - BACKOFF * banana_rot(kp, frame)[..., :, 2]


def panel_point(kp, frame):
    p = banana_backoff(kp, frame).clone()
    p[..., 2] = torch.clamp(p[..., 2] + 0.10, min=PANEL_CLEAR)
    return p


def reward_over_panel(ee_pos, ee_rot, kp, frame, gripper):
    below = (PANEL_CLEAR - 0.02 - ee_pos[..., 2]).clamp(min=0.0)  # the fingers under the panel's top
    return reach_rot(ee_pos, ee_rot, panel_point(kp, frame), banana_rot(kp, frame), w_align=0.2) - 2.0 * below


def done_over_panel(ee_pos, ee_rot, kp, frame, gripper):
    return reached_rot(ee_pos, ee_rot, panel_point(kp, frame), banana_rot(kp, frame), tol=0.03, align_tol=0.15)


def reward_banana_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach_rot(ee_pos, ee_rot, banana_backoff(kp, frame), banana_rot(kp, frame))


def done_banana_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached_rot(ee_pos, ee_rot, banana_backoff(kp, frame), banana_rot(kp, frame), tol=0.015, align_tol=0.08)


def reward_banana_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach_rot(ee_pos, ee_rot, banana_grasp_point(kp, frame), banana_rot(kp, frame))


def done_banana_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached_rot(ee_pos, ee_rot, banana_grasp_point(kp, frame), banana_rot(kp, frame), tol=0.008,
                       align_tol=0.03)


# place_item: the held banana straight up to LIFT_TO; over the plate, leaning toward it; down to
# RELEASE over it and let go
def lift_point(kp, frame):
    p = banana_grasp_point(kp, frame).clone()
    p[..., 2] = torch.clamp(p[..., 2], min=LIFT_TO)
    return p


def reward_lift(ee_pos, ee_rot, kp, frame, gripper):
    return reach_rot(ee_pos, ee_rot, lift_point(kp, frame), banana_rot(kp, frame), w_align=0.1) - (1.0 - gripper)


def done_lift(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - lift_point(kp, frame), dim=-1) < 0.03


def plate_rot(kp):
    return lean_rot(kp["plate"])


def reward_over_plate(ee_pos, ee_rot, kp, frame, gripper):
    target = kp["plate"] + OVER_PLATE * up_like(kp["plate"])
    return reach_rot(ee_pos, ee_rot, target, plate_rot(kp)) - (1.0 - gripper)


def done_over_plate(ee_pos, ee_rot, kp, frame, gripper):
    target = kp["plate"] + OVER_PLATE * up_like(kp["plate"])
    return reached_rot(ee_pos, ee_rot, target, plate_rot(kp), tol=0.02, align_tol=0.1)


def reward_lower(ee_pos, ee_rot, kp, frame, gripper):
    target = kp["plate"] + RELEASE * up_like(kp["plate"])
    return reach_rot(ee_pos, ee_rot, target, plate_rot(kp)) - (1.0 - gripper)


def done_lower(ee_pos, ee_rot, kp, frame, gripper):
    target = kp["plate"] + RELEASE * up_like(kp["plate"])
    return reached_rot(ee_pos, ee_rot, target, plate_rot(kp), tol=0.015, align_tol=0.08)
