# ruff: noqa: F821
"""IKER-style reward program for RoboSeek-DrawerPlacing-v1 (Kinova Gen3).

This file mimics the code IKER's VLM writes (Patel et al. 2025, "A Real-to-Sim-to-Real Approach
to Robotic Manipulation with VLM-Generated Iterative Keypoint Rewards"): per stage a Python reward
over keypoints, the end-effector pose and the gripper state. No VLM wrote it: it was written by
hand, once, from the task's description alone (its step table: names, gripper modes, the objects'
keypoint names), the way the VLM is asked to, and frozen before any roboseek figure was seen. It is
loaded by ``baselines.iker.program`` into a namespace holding only ``torch`` and the names defined
here (a text that loads modules or holds double underscores is refused, as ReKep's ``exec_safe``
refuses it).

Keypoints (``kp[name]``: [N, 3] world positions, ``frame[name]``: [N, 3, 3], columns x, y, z; z
is the approach direction, as perception gives it) are the ones the pointing prior gives on the
trial's image, lifted with the robot's depth; the derived ones come from the step table's nominal
offsets, like every other method's. ``ee_pos`` [N, 3], ``ee_rot`` [N, 3, 3] (the TCP: z where the
fingers point, x the closing direction), ``gripper`` [N] (1 open, 0 closed). The world's z is up,
the table top at z = 0. What is held moves rigidly with the hand (a grasped keypoint is at the
TCP), so rewards of a held object are written over the TCP.

Revisions (the fairness checklist caps them; each is reported in docs/baselines-iker.md): 1, the
first text; 2, the handle is grasped upright (the TCP's y up, as the task's steps say of a front)
rather than either way up: a grasp turned over put every keypoint the task derives from it (the
tray, the push) below the hand. Revision 2 followed IKER's own first 10 proxy-real trials, as a
VLM revises its code from the execution history; no roboseek figure was looked at.
"""

TASK = "RoboSeek-DrawerPlacing-v1"

# keypoint name -> the task step whose keypoint it is
KEYPOINTS = {
    "handle": "grasp_handle",
    "handle_open": "open_drawer",
    "banana": "grasp_banana",
    "above_tray": "place_banana",
    "front_closed": "close_drawer",
}

# stages in order; ``step``: the task step the stage belongs to; ``gripper``: open or closed while
# it runs; ``end``: close / open the gripper once the stage is done; ``observe``: the keypoints the
# stage's policy sees (relative to the TCP); ``max_steps``: its budget of control steps (20 Hz)
STAGES = [
    {"name": "handle_pregrasp", "step": "grasp_handle", "gripper": "open", "observe": ["handle"], "max_steps": 100},
    {"name": "handle_grasp", "step": "grasp_handle", "gripper": "open", "end": "close", "observe": ["handle"],
     "max_steps": 50},
    {"name": "pull", "step": "open_drawer", "gripper": "closed", "observe": ["handle_open"], "max_steps": 70},
    {"name": "handle_release", "step": "grasp_banana", "gripper": "open", "observe": ["handle_open"], "max_steps": 50},
    {"name": "banana_pregrasp", "step": "grasp_banana", "gripper": "open", "observe": ["banana"], "max_steps": 120},
    {"name": "banana_grasp", "step": "grasp_banana", "gripper": "open", "end": "close", "observe": ["banana"],
     "max_steps": 50},
    {"name": "lift", "step": "place_banana", "gripper": "closed", "observe": ["banana"], "max_steps": 50},
    {"name": "carry", "step": "place_banana", "gripper": "closed", "observe": ["above_tray"], "max_steps": 100},
    {"name": "lower", "step": "place_banana", "gripper": "closed", "end": "open", "observe": ["above_tray"],
     "max_steps": 50},
    {"name": "push_above", "step": "close_drawer", "gripper": "closed", "observe": ["handle_open", "front_closed"],
     "max_steps": 80},
    {"name": "push_down", "step": "close_drawer", "gripper": "closed", "observe": ["handle_open", "front_closed"],
     "max_steps": 50},
    {"name": "push", "step": "close_drawer", "gripper": "closed", "observe": ["front_closed"], "max_steps": 80},
]

UP = (0.0, 0.0, 1.0)


def up_like(p):
    return torch.tensor(UP, dtype=p.dtype, device=p.device).expand_as(p)


def approach(frame):
    return frame[..., :, 2]


def across(frame):
    return frame[..., :, 0]


def alignment_cost(ee_rot, frame):
    """0 when the fingers point along the keypoint's approach and close across it (either way)."""
    z = 1.0 - (ee_rot[..., :, 2] * approach(frame)).sum(-1)
    x = 1.0 - (ee_rot[..., :, 0] * across(frame)).sum(-1).abs()
    return z + x


def upright_alignment_cost(ee_rot, frame):
    """0 when the fingers point along the keypoint's approach with the TCP's x along the
    keypoint's x (one way: a front is grasped with the TCP's y up, as the task's steps say)."""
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


# grasp_handle: 8 cm in front of the handle, fingers along its approach; then onto it and close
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


# open_drawer: the held handle (at the TCP) to where the drawer is open
def reward_pull(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, kp["handle_open"], frame["handle_open"], upright=True) - (1.0 - gripper)


def done_pull(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, kp["handle_open"], frame["handle_open"], tol=0.015, align_tol=0.1, upright=True)


# grasp_banana: let go of the handle, back off and rise; above the banana pointing down; onto it
def release_point(kp, frame):
    p = kp["handle_open"]
    return p - 0.06 * approach(frame["handle_open"]) + 0.10 * up_like(p)


def reward_handle_release(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - release_point(kp, frame), dim=-1)
    return -d + 0.5 * (1.0 - torch.tanh(d / 0.02))


def done_handle_release(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - release_point(kp, frame), dim=-1) < 0.02


def above_banana(kp):
    return kp["banana"] + 0.08 * up_like(kp["banana"])


def reward_banana_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, above_banana(kp), frame["banana"])


def done_banana_pregrasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, above_banana(kp), frame["banana"], tol=0.02, align_tol=0.1)


def reward_banana_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, kp["banana"], frame["banana"])


def done_banana_grasp(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, kp["banana"], frame["banana"], tol=0.008)


# place_banana: the held banana (at the TCP) up, over the tray, down into it, let go
def lift_point(kp):
    return kp["banana"] + 0.15 * up_like(kp["banana"])


def reward_lift(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, lift_point(kp), frame["banana"], w_align=0.1) - (1.0 - gripper)


def done_lift(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - lift_point(kp), dim=-1) < 0.03


def over_tray(kp):
    return kp["above_tray"] + 0.12 * up_like(kp["above_tray"])


def reward_carry(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, over_tray(kp), frame["above_tray"]) - (1.0 - gripper)


def done_carry(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, over_tray(kp), frame["above_tray"], tol=0.02, align_tol=0.08)


def reward_lower(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, kp["above_tray"], frame["above_tray"]) - (1.0 - gripper)


def done_lower(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, kp["above_tray"], frame["above_tray"], tol=0.015, align_tol=0.08)


# close_drawer: fingers closed, pointing down; over the open front on the robot's side, down in
# front of it, then push the front back to where it is closed (and 3 cm past: the carcass stops it)
def push_start(kp, frame):
    p = kp["handle_open"]
    return p - 0.015 * approach(frame["handle_open"]) + 0.05 * up_like(p)


def above_push_start(kp, frame):
    return push_start(kp, frame) - 0.05 * approach(frame["handle_open"]) + 0.08 * up_like(kp["handle_open"])


def push_end(kp, frame):
    return kp["front_closed"] + 0.03 * approach(frame["handle_open"])


def reward_push_above(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, above_push_start(kp, frame), frame["front_closed"])


def done_push_above(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, above_push_start(kp, frame), frame["front_closed"], tol=0.02, align_tol=0.08)


def reward_push_down(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, push_start(kp, frame), frame["front_closed"])


def done_push_down(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, push_start(kp, frame), frame["front_closed"], tol=0.012, align_tol=0.08)


def reward_push(ee_pos, ee_rot, kp, frame, gripper):
    return reach_reward(ee_pos, ee_rot, push_end(kp, frame), frame["front_closed"])


def done_push(ee_pos, ee_rot, kp, frame, gripper):
    return reached(ee_pos, ee_rot, push_end(kp, frame), frame["front_closed"], tol=0.008, align_tol=0.08)
