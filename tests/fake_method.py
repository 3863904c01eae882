"""A fast stand-in Method for the benchmark's tests: it acts nowhere and reports a fixed outcome
per step (the first two steps holding, the second at its budget), then sleeps ``FAKE_METHOD_DELAY``
seconds, so that a test can kill a run between trials. Registered through a test-made entry point."""

from __future__ import annotations

import os
import time

from roboseek_ms.execute.runner import StepOutcome


class FakeMethod:
    name = "fake"

    def __init__(self, **_):
        pass

    def prepare(self, env_id, robot, step_names) -> dict:
        return {"fake": True}

    def run_trial(self, robot, steps, pointer, hooks) -> dict:
        for i, s in enumerate(steps):
            hooks.before_step(s)
            held = [i < 2]
            hooks.after_step(s, StepOutcome(s.name, [s.budget if i == 1 else 3], [[0.5, 0.0, 0.3]], held))
        time.sleep(float(os.environ.get("FAKE_METHOD_DELAY", "0.3")))
        return {}
