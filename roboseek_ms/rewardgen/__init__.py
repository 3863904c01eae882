"""Task-completion reward code from a language model (``roboseek reward-gen``, docs/reward-gen.md).

- :mod:`~roboseek_ms.rewardgen.runtime`: the reward state a reward reads, the restricted namespace
  its code runs in, and the sandbox's child process;
- :mod:`~roboseek_ms.rewardgen.rules`: the AST allow-list;
- :mod:`~roboseek_ms.rewardgen.sandbox`: validation in order (rules, limited run, result, AUC);
- :mod:`~roboseek_ms.rewardgen.score`: the AUC of successes over failures;
- :mod:`~roboseek_ms.rewardgen.recordings`: recorded rollouts to run and score rewards on;
- :mod:`~roboseek_ms.rewardgen.prompt`, :mod:`~roboseek_ms.rewardgen.llm`: the prompt, the models
  and the answer cache;
- :mod:`~roboseek_ms.rewardgen.reward_file`: the file ``roboseek cem`` and ``pipeline`` take.

Nothing here knows a simulator: tasks declare their reward state with it, and
:mod:`roboseek_ms.loop.reward_gen` records rollouts and runs the command.
"""
