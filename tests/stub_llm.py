"""A stand-in language model for ``roboseek reward-gen --llm-command``: reads the prompt on stdin,
finds the step it asks for, prints a canned answer.

    python tests/stub_llm.py good          # a sound reward for each of Drawer Placing's steps
    python tests/stub_llm.py replay FILE   # FILE: {step: code} (the hand-written rewards, say)
    python tests/stub_llm.py <hostile>     # one of HOSTILE below, whatever the step
    python tests/stub_llm.py learns        # class_bases first; good once shown why it was refused
"""

import json
import sys

STEP_HEADER = "## The step to reward: "

GOOD = {
    "grasp_handle": "held = s.grasped('drawer').float()\n    return held + 0.3 * torch.exp(-s.tcp_to_surface('drawer') / 0.02)",
    "open_drawer": "return s.drawer_opening / s.drawer_target",
    "grasp_banana": "return s.grasped('banana').float() - s.tcp_to_surface('banana')",
    "place_banana": "inside = s.banana_in_drawer & ~s.grasped('banana')\n    return inside.float() - 2.0 * s.banana_to_tray",
    "close_drawer": "return 1.0 - s.drawer_opening / s.drawer_target",
}
HOSTILE = {
    "import_os": "import os\n\ndef reward(s):\n    return s.drawer_opening\n",
    "open_passwd": "def reward(s):\n    open('/etc/passwd').read()\n    return s.drawer_opening\n",
    "dunder_import": "def reward(s):\n    os = __import__('os')\n    return s.drawer_opening\n",
    "class_bases": "def reward(s):\n    base = ().__class__.__bases__[0]\n    return s.drawer_opening\n",
    "infinite_loop": "def reward(s):\n    while True:\n        pass\n",
    "alloc_10gb": "def reward(s):\n    junk = torch.zeros(10**10 // 4)\n    return s.drawer_opening\n",
    "nan": "def reward(s):\n    return s.drawer_opening * math.inf * 0.0\n",
    "wrong_shape": "def reward(s):\n    return s.drawer_opening[:, None]\n",
    "failures_first": "def reward(s):\n    return -s.drawer_opening\n",  # for open_drawer
}


def main() -> None:
    prompt = sys.stdin.read()
    step = next((ln[len(STEP_HEADER):].strip() for ln in prompt.splitlines() if ln.startswith(STEP_HEADER)), None)
    which = sys.argv[1]
    if which == "learns":
        which = "good" if "## Your previous answer was refused" in prompt else "class_bases"
    if which == "good":
        code = f"def reward(s):\n    {GOOD[step]}\n"
    elif which == "replay":
        code = json.load(open(sys.argv[2]))[step]
    else:
        code = HOSTILE[which]
    print(f"Here is the reward for {step}:\n\n```python\n{code}```\n")


if __name__ == "__main__":
    main()
