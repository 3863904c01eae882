"""The prompt that asks a language model for one step's task-completion reward.

RoboSeek has a language model write each step's reward code "based on a set of provided
examples" (the paper's implementation details). The prompt follows that recipe, with the shape
of Eureka's and Text2Reward's prompts (the environment's state as code-level names, the rules of
the answer, worked examples, one code block back): the task's description and steps, the step to
reward and what completing it means, the reward state with shapes and units
(:class:`~roboseek_ms.rewardgen.runtime.Quantity`), what the code may use, and the hand-written
rewards of other steps and tasks as examples.
"""

from __future__ import annotations

import hashlib
import inspect
from dataclasses import dataclass

from roboseek_ms.rewardgen.rules import MAX_LOOP
from roboseek_ms.rewardgen.runtime import BUILTINS, MATH_NAMES, TENSOR_ATTRIBUTES, TORCH_FUNCTIONS, TORCH_NAMESPACES

STEP_HEADER = "## The step to reward: "
"""The line that names the step (a stub model reads it)."""


@dataclass(frozen=True)
class Example:
    title: str
    """Which task and step the reward belongs to, and what completing that step means."""
    code: str


def prompt_hash(prompt: str) -> str:
    return hashlib.sha256(prompt.encode()).hexdigest()


def _steps_table(steps) -> str:
    rows = []
    for s in steps:
        kp = f"{s.object}/{s.keypoint}" + (" (perceived)" if s.frame is None else f" (derived in {s.frame}'s frame)")
        rows.append(f"- {s.name}: keypoint {kp}, gripper {s.gripper}" + (f" -- done: {s.doc}" if s.doc else ""))
    return "\n".join(rows)


def build_prompt(env_id: str, task_doc: str, steps, step_name: str, quantities, examples: list[Example]) -> str:
    """The prompt for ``step_name`` of the task (module docstring); ``steps`` are TaskSteps."""
    step = next(s for s in steps if s.name == step_name)
    torch_names = sorted(TORCH_FUNCTIONS) + [f"{k}.{n}" for k, v in TORCH_NAMESPACES.items() for n in sorted(v)]
    parts = [
        "You write the task-completion reward of one step of a robot manipulation task, as Python code. "
        "A cross-entropy-method optimizer ranks candidate keypoints by this reward, read once at the end of "
        "each rollout of the step: it must be higher the more completely the step is done, and rank every "
        "successful rollout above every failed one.",
        f"## Task {env_id}\n{inspect.cleandoc(task_doc or '')}",
        f"## Steps, in order\n{_steps_table(steps)}",
        f"{STEP_HEADER}{step.name}\nIt acts on {step.object}/{step.keypoint} with the gripper {step.gripper}"
        + (f". Done: {step.doc}." if step.doc else "."),
        "## The reward state `s` (N environments at once; read-only)\n"
        + "\n".join(f"- {q.describe()}" for q in quantities)
        + "\n- s.num_envs: int N; s.device: the tensors' device",
        "## Rules\n"
        "- Define `def reward(s):` returning a float tensor of shape [N] (one finite value per environment, on "
        "s.device). Bool quantities need `.float()` before arithmetic.\n"
        "- Use only arithmetic, comparisons, `if`, assignments, the reward state, and these names: "
        f"torch.{{{', '.join(torch_names)}}}; math.{{{', '.join(sorted(MATH_NAMES))}}}; tensor methods "
        f"{{{', '.join(sorted(TENSOR_ATTRIBUTES))}}}; builtins {{{', '.join(sorted(BUILTINS))}}}.\n"
        f"- No imports, no names or attributes starting with `_`, no while loops; `for` only over "
        f"range(<constant>) of at most {MAX_LOOP} iterations; no constants above 1e6.\n"
        "- Measure task completion in the scene's state; never a distance to a keypoint (the keypoint is what "
        "is being searched for).",
        "## Examples: hand-written rewards of other steps\n" + "\n\n".join(
            f"# {e.title}\n```python\n{e.code.strip()}\n```" for e in examples),
        f"## Answer\nOne ```python code block defining reward(s) for the step {step.name}, nothing else.",
    ]
    return "\n\n".join(parts) + "\n"
