"""Asking a language model, and keeping its answers.

Two kinds of model: a command (any program that reads the prompt on stdin and prints its answer:
a local model runner, a script) and an OpenAI-compatible chat-completions endpoint, reached with
the standard library (the key read from an environment variable at call time, never written to a
file or a report). Answers are cached by prompt hash and model, so a rerun needs no model.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shlex
import subprocess
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from roboseek_ms.rewardgen.rules import RewardRejected
from roboseek_ms.rewardgen.runtime import ENTRY
from roboseek_ms.utils.io import save_atomic

class ModelError(RuntimeError):
    """The model could not be asked or gave no usable answer (the command, URL and why)."""


SYSTEM = "You write short, correct PyTorch reward functions. Answer with one Python code block."


@dataclass(frozen=True)
class CommandModel:
    """``command`` run with the prompt on stdin; its stdout is the answer."""

    command: str
    timeout_s: float = 600.0

    @property
    def model_id(self) -> str:
        return f"command: {self.command}"

    def __call__(self, prompt: str) -> str:
        try:
            proc = subprocess.run(shlex.split(self.command), input=prompt, capture_output=True, text=True,
                                  timeout=self.timeout_s)
        except FileNotFoundError as e:
            raise FileNotFoundError(f"--llm-command {self.command!r}: {e.strerror}: {e.filename}") from None
        except subprocess.TimeoutExpired:
            raise ModelError(f"--llm-command {self.command!r} gave no answer within {self.timeout_s:g} s") from None
        if proc.returncode != 0:
            tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
            raise ModelError(f"--llm-command {self.command!r} exited with {proc.returncode}: {tail}")
        return proc.stdout


@dataclass(frozen=True)
class ChatModel:
    """An OpenAI-compatible ``POST <url>/chat/completions`` (``url`` may name the full path)."""

    url: str
    model: str
    key_env: str = "OPENAI_API_KEY"
    """The environment variable holding the API key (read at call time; unset: no key sent)."""
    timeout_s: float = 600.0
    temperature: float = 0.0

    @property
    def endpoint(self) -> str:
        u = self.url.rstrip("/")
        return u if u.endswith("/chat/completions") else u + "/chat/completions"

    @property
    def model_id(self) -> str:
        return f"{self.model} @ {self.endpoint}"

    def __call__(self, prompt: str) -> str:
        body = {"model": self.model, "temperature": self.temperature,
                "messages": [{"role": "system", "content": SYSTEM}, {"role": "user", "content": prompt}]}
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(self.key_env)
        if key:
            headers["Authorization"] = f"Bearer {key}"
        req = urllib.request.Request(self.endpoint, data=json.dumps(body).encode(), headers=headers, method="POST")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as r:
                data = json.loads(r.read().decode())
        except urllib.error.HTTPError as e:
            detail = e.read().decode(errors="replace")[:300]
            raise ModelError(f"--llm-url {self.endpoint}: HTTP {e.code} {e.reason}: {detail}") from None
        except urllib.error.URLError as e:
            raise ModelError(f"--llm-url {self.endpoint}: {e.reason}") from None
        try:
            return data["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError):
            raise ModelError(f"--llm-url {self.endpoint}: no choices[0].message.content in the answer "
                               f"({str(data)[:200]})") from None


_BLOCK = re.compile(r"```[ \t]*([A-Za-z0-9_+-]*)[ \t]*\n(.*?)```", re.S)


def extract_code(answer: str) -> str:
    """The first fenced code block that defines ``reward`` (else the answer itself, where it does);
    :class:`RewardRejected` (rule ``no-code``) where there is none."""
    blocks = [body for lang, body in _BLOCK.findall(answer) if lang.lower() in ("", "python", "py", "python3")]
    for body in blocks:
        if re.search(rf"^\s*def\s+{ENTRY}\s*\(", body, re.M):
            return body.strip("\n") + "\n"
    if not blocks and re.search(rf"^def\s+{ENTRY}\s*\(", answer, re.M):
        return answer.strip("\n") + "\n"
    raise RewardRejected("no-code", f"the model's answer holds no code block defining {ENTRY}(s) "
                         f"({len(blocks)} code blocks, {len(answer)} characters)", None, "the model's answer")


class AnswerCache:
    """Answers under ``root``, one JSON file per (prompt hash, model)."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def path(self, prompt_sha256: str, model_id: str) -> Path:
        m = hashlib.sha256(model_id.encode()).hexdigest()[:12]
        return self.root / f"{prompt_sha256}-{m}.json"

    def get(self, prompt_sha256: str, model_id: str) -> str | None:
        p = self.path(prompt_sha256, model_id)
        if not p.exists():
            return None
        d = json.loads(p.read_text())
        return d["answer"] if d.get("prompt_sha256") == prompt_sha256 and d.get("model") == model_id else None

    def put(self, prompt_sha256: str, model_id: str, answer: str) -> Path:
        p = self.path(prompt_sha256, model_id)
        save_atomic({"model": model_id, "prompt_sha256": prompt_sha256, "answer": answer,
                     "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}, p)
        return p


def default_cache_dir() -> Path:
    root = os.environ.get("ROBOSEEK_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "roboseek_ms")
    return Path(root) / "reward-gen"


def ask(model, prompt: str, prompt_sha256: str, cache: AnswerCache | None) -> tuple[str, bool]:
    """(answer, from_cache)."""
    if cache is not None:
        hit = cache.get(prompt_sha256, model.model_id)
        if hit is not None:
            return hit, True
    answer = model(prompt)
    if cache is not None:
        cache.put(prompt_sha256, model.model_id, answer)
    return answer, False
