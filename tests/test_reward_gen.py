"""Reward code from a language model (``roboseek reward-gen``): the AST allow-list, the sandbox's
limits, the result checks, the AUC, answer extraction and the cache, the reward file, and CEM with
generated rewards. The model is always ``tests/stub_llm.py`` (canned answers); no test calls a
network model. ``tests/data/drawer_placing_rollouts.json`` holds rollouts of Drawer Placing's five
steps recorded by the command itself (library world, seeds 0-2, the default perturbations)."""

from __future__ import annotations

import http.server
import json
import shutil
import sys
import threading
from pathlib import Path

import gymnasium as gym
import pytest
import torch

from roboseek_ms.cli import main
from roboseek_ms.keypoints.attention_file import read_attention_rewards, write_attention
from roboseek_ms.loop.reward_gen import RewardGenCmd, generate_step, resolve_task, step_prompt
from roboseek_ms.rewardgen.llm import AnswerCache, ChatModel, CommandModel, ModelError, ask, extract_code
from roboseek_ms.rewardgen.prompt import STEP_HEADER, prompt_hash
from roboseek_ms.rewardgen.recordings import StepRollouts, read_rollouts
from roboseek_ms.rewardgen.reward_file import code_hash, install_rewards, load_rewards, read_reward_file
from roboseek_ms.rewardgen.rules import RewardRejected, check_program
from roboseek_ms.rewardgen.runtime import SAFE_TORCH, check_result, compile_reward, recorded_state
from roboseek_ms.rewardgen.sandbox import SandboxLimits, run_in_sandbox, validate_reward
from roboseek_ms.rewardgen.score import ranking_auc
from roboseek_ms.tasks.kinova_gen3 import drawer_placing as dp

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import stub_llm  # noqa: E402

ROLLOUTS = HERE / "data" / "drawer_placing_rollouts.json"
STEPS = ["grasp_handle", "open_drawer", "grasp_banana", "place_banana", "close_drawer"]
HAND_WRITTEN = {s: getattr(dp, f"reward_{s}") for s in STEPS}
Q = dp.REWARD_STATE
STUB = f"{sys.executable} {HERE / 'stub_llm.py'}"


@pytest.fixture(scope="module")
def recorded() -> dict[str, StepRollouts]:
    return read_rollouts(ROLLOUTS)[1]


def tiny() -> StepRollouts:
    """Four rollouts of open_drawer, two opened (success) and two not."""
    n = 4
    state = {"drawer_opening": torch.tensor([0.0, 0.05, 0.15, 0.16]), "drawer_target": 0.15,
             "banana_in_drawer": torch.zeros(n, dtype=torch.bool), "banana_to_tray": torch.full((n,), 0.3),
             "tcp_pos": torch.zeros(n, 3)}
    for a in dp.PARTS:
        state[f"grasped/{a}"] = torch.tensor([False, True, True, True]) if a == "drawer" else torch.zeros(n, dtype=bool)
        state[f"tcp_to_surface/{a}"] = torch.full((n,), 0.01)
        state[f"part_pos/{a}"] = torch.zeros(n, 3)
    return StepRollouts(state, torch.tensor([False, False, True, True]))


def rejected(fn, *a, **kw) -> RewardRejected:
    with pytest.raises(RewardRejected) as e:
        fn(*a, **kw)
    return e.value


# ------------------------------------------------------------------------- the AST allow-list
@pytest.mark.parametrize("name, rule, line", [
    ("import_os", "no-import", 1), ("open_passwd", "forbidden-name", 2), ("dunder_import", "private-name", 2),
    ("class_bases", "private-attribute", 2), ("infinite_loop", "unbounded-loop", 2), ("alloc_10gb", "size-limit", 2),
])
def test_the_ast_check_refuses_each_hostile_program_naming_rule_and_line(name, rule, line):
    e = rejected(check_program, stub_llm.HOSTILE[name], Q)
    assert (e.rule, e.line) == (rule, line), str(e)
    assert f"rule '{rule}'" in str(e) and f"line {line}" in str(e)


@pytest.mark.parametrize("code, rule", [
    ("def reward(s):\n    return torch.load('x')\n", "torch-function"),
    ("def reward(s):\n    return torch.hub.load('x')\n", "torch-function"),
    ("def reward(s):\n    return math.os\n", "math-function"),
    ("def reward(s):\n    return s.handle_pose\n", "unknown-quantity"),
    ("def reward(s):\n    return s.drawer_opening.register_hook(None)\n", "attribute-not-allowed"),
    ("def reward(s):\n    return getattr(s, 'x')\n", "forbidden-name"),
    ("def reward(s):\n    return eval('1')\n", "forbidden-name"),
    ("def reward(s):\n    for x in s.drawer_opening:\n        pass\n    return s.drawer_opening\n", "unbounded-loop"),
    ("def reward(s):\n    for i in range(10**5):\n        pass\n    return s.drawer_opening\n", "unbounded-loop"),
    ("def reward(s):\n    return sum(1 for i in range(int(s.drawer_opening[0])))\n", "unbounded-loop"),
    ("def reward(s):\n    f = lambda: 1\n    return s.drawer_opening\n", "no-lambda"),
    ("def reward(s):\n    try:\n        pass\n    except Exception:\n        pass\n", "no-try"),
    ("def reward(s):\n    return secret\n", "unknown-name"),
    ("def helper(s):\n    return s.drawer_opening\n", "entry"),
    ("def reward(s):\n    return s.drawer_opening +\n", "syntax"),
    ("x = open\ndef reward(s):\n    return s.drawer_opening\n", "top-level"),
])
def test_the_ast_check_names_the_rule_of_other_escapes(code, rule):
    assert rejected(check_program, code, Q).rule == rule


def test_the_hand_written_rewards_and_the_stub_programs_pass_the_ast_check():
    for s in STEPS:
        check_program(HAND_WRITTEN[s].code, Q)
        check_program(f"def reward(s):\n    {stub_llm.GOOD[s]}\n", Q)
    check_program("def reward(s):\n    total = torch.zeros(s.num_envs, device=s.device)\n    for i in range(3):\n"
                  "        total = total + s.tcp_pos[:, i].abs()\n    return torch.linalg.norm(s.tcp_pos, dim=-1) - total\n",
                  Q)


def test_the_restricted_namespace_holds_only_the_allowed_names():
    assert not hasattr(SAFE_TORCH, "load") and not hasattr(SAFE_TORCH, "save") and hasattr(SAFE_TORCH, "tanh")
    fn = compile_reward("def reward(s):\n    return open\n")  # past no AST check: the namespace alone
    with pytest.raises(NameError):
        fn(None)
    with pytest.raises(AttributeError):
        compile_reward("def reward(s):\n    return torch.from_file('/etc/passwd')\n")(None)


# ------------------------------------------------------------------------- the sandbox
def test_the_sandbox_stops_an_endless_program_at_its_cpu_limit():
    code = "def reward(s):\n    x = 0\n    for i in range(10**12):\n        x += i\n    return s.drawer_opening\n"
    e = rejected(run_in_sandbox, code, Q, tiny(), SandboxLimits(cpu_s=1.0))  # past the AST check
    assert e.rule == "cpu-limit"
    # bounded loops the AST check lets through, 10^9 iterations in all: the same limit stops them
    nested = ("def reward(s):\n    x = 0\n    for i in range(1000):\n        for j in range(1000):\n"
              "            for k in range(1000):\n                x += 1\n    return s.drawer_opening\n")
    assert rejected(validate_reward, nested, Q, tiny(), limits=SandboxLimits(cpu_s=1.0)).rule == "cpu-limit"


def test_the_sandbox_stops_a_10_gb_allocation_at_its_memory_limit():
    e = rejected(run_in_sandbox, "def reward(s):\n    x = torch.zeros(2500000000)\n    return s.drawer_opening\n", Q, tiny())
    assert (e.rule, e.line) == ("memory-limit", 2)
    # a size hidden from the AST check (it depends on the state) meets the same limit
    code = ("def reward(s):\n    n = int(s.drawer_opening.sum() * 1000000)\n    x = torch.zeros(n * n)\n"
            "    return s.drawer_opening\n")
    assert rejected(validate_reward, code, Q, tiny()).rule == "memory-limit"


@pytest.mark.parametrize("name, rule", [("nan", "result-finite"), ("wrong_shape", "result-shape"),
                                        ("failures_first", "auc-threshold")])
def test_validation_refuses_bad_results_and_rankings(name, rule):
    e = rejected(validate_reward, stub_llm.HOSTILE[name], Q, tiny())
    assert e.rule == rule, str(e)


@pytest.mark.parametrize("body, ok", [
    ("torch.zeros(s.num_envs) + s.drawer_opening", False), ("torch.ones(s.num_envs)", False),
    ("torch.zeros(s.num_envs, device=s.device) + s.drawer_opening", True),
    ("s.drawer_opening * float(s.drawer_opening.max() > 0.1)", True),  # needs the data: no verdict on meta
    ("torch.where(s.grasped('drawer'), torch.tensor(1.0), torch.tensor(0.0)) * s.drawer_opening", True),
])
def test_tensors_built_off_the_states_device_are_refused(body, ok):
    """A second run on states on torch's meta device finds tensors built on a fixed device (they
    would break on the GPU simulator's states) without a GPU."""
    code = f"def reward(s):\n    return {body}\n"
    if ok:
        validate_reward(code, Q, tiny(), threshold=0.0)
    else:
        assert rejected(validate_reward, code, Q, tiny(), threshold=0.0).rule == "result-device"


def test_result_checks_name_type_shape_dtype_device_and_finiteness():
    assert check_result(1.0, 4, "cpu")[0] == "result-type"
    assert check_result(torch.zeros(4, 1), 4, "cpu")[0] == "result-shape"
    assert check_result(torch.zeros(4, dtype=torch.bool), 4, "cpu")[0] == "result-dtype"
    assert check_result(torch.zeros(4, device="meta"), 4, "cpu")[0] == "result-device"
    assert check_result(torch.tensor([0.0, float("nan"), 1.0, 2.0]), 4, "cpu")[0] == "result-finite"
    assert check_result(torch.zeros(4), 4, "cpu") is None


def test_ranking_auc_by_hand():
    ok = torch.tensor([False, False, True, True])
    # successes 0.35 and 0.8 against failures 0.1 and 0.4: 3 of 4 pairs in order
    assert ranking_auc(torch.tensor([0.1, 0.4, 0.35, 0.8]), ok) == 0.75
    assert ranking_auc(torch.tensor([1.0, 1.0, 1.0, 1.0]), ok) == 0.5  # ties count a half
    assert ranking_auc(torch.tensor([2.0, 3.0, 0.0, 1.0]), ok) == 0.0
    with pytest.raises(ValueError, match="successful and failed"):
        ranking_auc(torch.zeros(2), torch.tensor([True, True]))


# ------------------------------------------------------------------------- on recorded rollouts
def test_the_recorded_rollouts_hold_successes_and_failures_of_every_step(recorded):
    assert sorted(recorded) == sorted(STEPS)
    for s, r in recorded.items():
        assert 0 < int(r.success.sum()) < r.num_envs, s
        assert r.hand_written.shape == (r.num_envs,)


def test_the_hand_written_rewards_replayed_as_generated_code_give_the_same_values(recorded):
    """The replay stub's programs: the sandbox's values equal the hand-written reward's on the
    live env (recorded with the rollouts), to float precision, and pass at the default threshold."""
    for s in STEPS:
        r = recorded[s]
        values = run_in_sandbox(HAND_WRITTEN[s].code, Q, r)
        assert torch.allclose(values, r.hand_written, atol=1e-6, rtol=0), s
        # in this process too, with the restricted namespace
        fn = compile_reward(HAND_WRITTEN[s].code)
        live = fn(recorded_state(r.state, Q, r.num_envs)).double()
        assert torch.equal(live, values), s


def test_the_good_stub_programs_are_accepted_above_the_threshold(recorded):
    for s in STEPS:
        fig = validate_reward(f"def reward(s):\n    {stub_llm.GOOD[s]}\n", Q, recorded[s], where=f"step {s}")
        assert fig["auc"] >= 0.9 and fig["rollouts"] == recorded[s].num_envs, (s, fig)
        assert fig["validation_s"] < 30


# ------------------------------------------------------------------------- the model side
def test_extract_code_takes_the_fenced_block_that_defines_reward():
    assert extract_code("Sure:\n```python\ndef reward(s):\n    return s.x\n```\nDone.") == "def reward(s):\n    return s.x\n"
    assert extract_code("```\nprint(1)\n```\n```py\ndef reward(s):\n    return 1\n```").startswith("def reward")
    assert extract_code("def reward(s):\n    return 1\n") == "def reward(s):\n    return 1\n"
    assert rejected(extract_code, "I cannot help with that.").rule == "no-code"


def test_answers_are_cached_by_prompt_hash_and_model(tmp_path):
    cache = AnswerCache(tmp_path)
    prompt = f"{STEP_HEADER}open_drawer\n"
    model = CommandModel(f"{STUB} good")
    answer, hit = ask(model, prompt, prompt_hash(prompt), cache)
    assert not hit and "s.drawer_opening / s.drawer_target" in answer
    broken = CommandModel("false")  # a model that cannot answer: the cache answers for it
    assert cache.get(prompt_hash(prompt), broken.model_id) is None
    assert ask(CommandModel(f"{STUB} good"), prompt, prompt_hash(prompt), cache) == (answer, True)
    with pytest.raises(ModelError, match="exited with 1"):
        ask(broken, prompt, prompt_hash(prompt), cache)


def test_the_chat_endpoint_is_asked_with_the_key_from_the_environment(monkeypatch):
    """An OpenAI-compatible stub server on localhost, in a thread."""
    seen = {}

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_POST(self):
            seen["path"], seen["auth"] = self.path, self.headers.get("Authorization")
            seen["body"] = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            out = json.dumps({"choices": [{"message": {"content": "```python\ndef reward(s):\n    return 1\n```"}}]})
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.end_headers()
            self.wfile.write(out.encode())

        def log_message(self, *a):
            pass

    server = http.server.HTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        monkeypatch.setenv("STUB_KEY", "sk-test")
        model = ChatModel(f"http://127.0.0.1:{server.server_port}/v1", "stub-model", key_env="STUB_KEY")
        assert extract_code(model("hello")) == "def reward(s):\n    return 1\n"
        assert seen["path"] == "/v1/chat/completions" and seen["auth"] == "Bearer sk-test"
        assert seen["body"]["model"] == "stub-model" and seen["body"]["messages"][-1]["content"] == "hello"
        assert "sk-test" not in model.model_id
    finally:
        server.shutdown()


# ------------------------------------------------------------------------- the command and the file
@pytest.mark.parametrize("kwargs, message", [
    ({}, "give one model"), ({"llm_command": "x", "llm_url": "http://h"}, "give one model"),
    ({"llm_url": "http://h"}, "needs --model"), ({"llm_command": "x", "out": Path("r.txt")}, ".json"),
    ({"llm_command": "x", "auc_threshold": 1.5}, "auc-threshold"), ({"llm_command": "x", "cpu_s": 0.0}, "limits"),
    ({"llm_command": "x", "world": "proxy-real"}, "proxy-real"), ({"llm_command": "x", "task": "Oven"}, None),
])
def test_reward_gen_config_errors_name_the_flag(kwargs, message):
    if message is None:
        with pytest.raises(ValueError, match="unknown task 'Oven'.*DrawerPlacing"):
            resolve_task(RewardGenCmd(**kwargs).task)
        assert resolve_task("RoboSeek-DrawerPlacing-v1") == resolve_task("DrawerPlacing") == dp.ENV_ID
        return
    with pytest.raises(ValueError, match=message):
        RewardGenCmd(**kwargs)


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """``roboseek reward-gen`` over the recorded rollouts with the good stub: every step."""
    d = tmp_path_factory.mktemp("reward_gen")
    shutil.copy(ROLLOUTS, d / "rollouts.json")
    rc = main(["reward-gen", "--llm-command", f"{STUB} good", "--rollouts", str(d / "rollouts.json"),
               "--out", str(d / "rewards.json"), "--cache-dir", str(d / "cache"), "--report", str(d / "report.json")])
    return rc, d


def test_reward_gen_accepts_the_good_programs_and_writes_their_provenance(generated):
    rc, d = generated
    assert rc == 0
    data = read_reward_file(d / "rewards.json")
    assert sorted(data["steps"]) == sorted(STEPS) and data["refused"] == {}
    for e in data["steps"].values():
        assert e["validation"]["auc"] >= 0.9 and e["code_sha256"] == code_hash(e["code"])
        assert len(e["prompt_sha256"]) == 64 and e["model"].startswith("command: ")
    rep = json.loads((d / "report.json").read_text())
    assert rep["accepted"] == sorted(STEPS) and set(rep["validation"]) == set(STEPS)


def test_a_rerun_needs_no_model(generated, tmp_path):
    """The answers are cached by prompt hash and model: with the model gone, a rerun still works."""
    _, d = generated
    stub = tmp_path / "stub_copy.py"
    shutil.copy(HERE / "stub_llm.py", stub)
    args = ["reward-gen", "--llm-command", f"{sys.executable} {stub} good", "--rollouts", str(d / "rollouts.json"),
            "--cache-dir", str(tmp_path / "cache"), "--step", "open_drawer"]
    assert main([*args, "--out", str(tmp_path / "first.json")]) == 0
    stub.unlink()
    assert main([*args, "--out", str(tmp_path / "again.json")]) == 0
    first, again = (read_reward_file(tmp_path / f)["steps"]["open_drawer"] for f in ("first.json", "again.json"))
    assert (first["from_cache"], again["from_cache"]) == (False, True)
    assert first["code"] == again["code"] and first["prompt_sha256"] == again["prompt_sha256"]
    assert main([*args, "--out", str(tmp_path / "none.json"), "--no-cache"]) == 2  # asked: the model is gone


@pytest.mark.parametrize("name, rule", [
    ("import_os", "no-import"), ("open_passwd", "forbidden-name"), ("dunder_import", "private-name"),
    ("class_bases", "private-attribute"), ("infinite_loop", "unbounded-loop"), ("alloc_10gb", "size-limit"),
    ("nan", "result-finite"), ("wrong_shape", "result-shape"), ("failures_first", "auc-threshold"),
])
def test_each_hostile_answer_of_the_stub_model_is_refused_with_its_rule(recorded, name, rule):
    """The whole chain of one step (ask the stub, extract, validate on open_drawer's recordings)."""
    cfg = RewardGenCmd(llm_command=f"{STUB} {name}")
    prompt = f"{STEP_HEADER}open_drawer\n"
    out = generate_step(cfg.language_model(), None, prompt, Q, recorded["open_drawer"], cfg, "step open_drawer")
    assert out["rule"] == rule and out["code"] == stub_llm.HOSTILE[name] and out["attempts"] == 1, out


def test_reward_gen_refuses_a_hostile_answer_and_says_which_rule(generated, capsys):
    _, d = generated
    rc = main(["reward-gen", "--llm-command", f"{STUB} class_bases", "--rollouts", str(d / "rollouts.json"),
               "--out", str(d / "hostile.json"), "--no-cache", "--step", "open_drawer"])
    assert rc == 1
    out = capsys.readouterr().out
    assert "refused, rule 'private-attribute' line 2" in out
    data = read_reward_file(d / "hostile.json")
    assert data["steps"] == {} and data["refused"]["open_drawer"]["rule"] == "private-attribute"


def test_a_refused_answer_goes_back_to_the_model_with_its_rule(generated, tmp_path):
    _, d = generated
    rc = main(["reward-gen", "--llm-command", f"{STUB} learns", "--rollouts", str(d / "rollouts.json"),
               "--out", str(tmp_path / "r.json"), "--no-cache", "--step", "open_drawer", "--attempts", "2"])
    assert rc == 0
    e = read_reward_file(tmp_path / "r.json")["steps"]["open_drawer"]
    assert e["attempts"] == 2 and [r["rule"] for r in e["refused_before"]] == ["private-attribute"]
    assert e["prompt_sha256"] != e["refused_before"][0]["prompt_sha256"]
    rc = main(["reward-gen", "--llm-command", f"{STUB} class_bases", "--rollouts", str(d / "rollouts.json"),
               "--out", str(tmp_path / "r2.json"), "--no-cache", "--step", "open_drawer", "--attempts", "2"])
    r = read_reward_file(tmp_path / "r2.json")["refused"]["open_drawer"]
    assert rc == 1 and r["attempts"] == 2 and r["rule"] == "private-attribute" and len(r["refused_before"]) == 1


def test_the_prompt_shows_the_state_and_the_other_steps_but_not_the_step_itself(tmp_path):
    env = gym.make(dp.ENV_ID, obs_mode="state_dict", world="library", sim_backend="physx_cpu")
    try:
        p = step_prompt(env, "grasp_banana")
        assert f"{STEP_HEADER}grasp_banana" in p and "s.tcp_to_surface('drawer' | 'banana'): [N] float, m" in p
        assert HAND_WRITTEN["grasp_handle"].code.strip() in p and HAND_WRITTEN["close_drawer"].code.strip() in p
        assert "s.grasped(\"banana\").float() + 0.5" not in p  # the step's own hand-written reward
        assert prompt_hash(p) == prompt_hash(step_prompt(env, "grasp_banana"))

        # the reward file: installed rewards equal the hand-written ones where the code is theirs
        data = {"format": "roboseek-rewards/1", "env": dp.ENV_ID, "refused": {}, "steps": {}}
        for s in ("grasp_handle", "close_drawer"):
            c = HAND_WRITTEN[s].code
            data["steps"][s] = {"code": c, "code_sha256": code_hash(c), "model": "replay"}
        env.reset(seed=3)
        u = env.unwrapped
        before = {s.name: s.reward(u) for s in u.task_steps}
        tmp = tmp_path / "rewards.json"
        tmp.write_text(json.dumps(data))
        install_rewards(env, load_rewards(tmp, env))
        assert u.step_by_name("close_drawer").reward.provenance["model"] == "replay"
        assert u.step_by_name("open_drawer").reward is HAND_WRITTEN["open_drawer"]  # not in the file
        for s in u.task_steps:
            assert torch.equal(s.reward(u), before[s.name]), s.name
        # tampered code is refused; so is forged code that matches its hash but breaks a rule
        data["steps"]["close_drawer"]["code"] += "# edited\n"
        tmp.write_text(json.dumps(data))
        with pytest.raises(ValueError, match="not the code that was validated"):
            load_rewards(tmp, env)
        bad = "def reward(s):\n    return ().__class__\n"
        data["steps"]["close_drawer"].update(code=bad, code_sha256=code_hash(bad))
        tmp.write_text(json.dumps(data))
        with pytest.raises(RewardRejected, match=r"steps.close_drawer, line 2: rule 'private-attribute'"):
            load_rewards(tmp, env)
        data["env"] = "RoboSeek-Reach-v1"
        tmp.write_text(json.dumps(data))
        with pytest.raises(ValueError, match="field 'env'"):
            load_rewards(tmp, env)
    finally:
        env.close()


def test_cem_runs_with_generated_rewards_in_this_process_and_its_workers(generated, tmp_path):
    """open_drawer's generated reward is the opening over the target (about 1 when open), the
    hand-written one the opening (about 0.15 m): every rollout, this process's and the worker's,
    used the file's."""
    _, d = generated
    report = tmp_path / "cem.json"
    rc = main(["cem", "--step", "open_drawer", "--world", "library", "--seed", "2", "--m", "2", "--k", "1",
               "--iters", "1", "--validation-scenes", "0", "--rollout-workers", "1", "--rewards",
               str(d / "rewards.json"), "--report", str(report), "--no-progress"])
    assert rc == 0
    rep = json.loads(report.read_text())
    assert rep["rewards"]["source"] == "generated" and rep["rollout_workers"] == 1
    assert rep["rewards"]["steps"]["open_drawer"]["validation"]["auc"] >= 0.9
    assert rep["reward_prior"] > 0.9 and rep["reward_final"] > 0.9


def test_an_attention_file_says_which_rewards_refined_it(tmp_path):
    prov = {"source": "generated", "file": "rewards.json", "steps": {"open_drawer": {"model": "m"}}}
    write_attention(tmp_path / "a.json", {"env": dp.ENV_ID, "rewards": prov}, {})
    write_attention(tmp_path / "old.json", {"env": dp.ENV_ID}, {})
    assert read_attention_rewards(tmp_path / "a.json") == prov
    assert read_attention_rewards(tmp_path / "old.json") == {"source": "hand-written"}
    assert read_attention_rewards(None) is None


@pytest.mark.slow
def test_cem_with_the_replayed_hand_written_rewards_equals_the_hand_written_run(tmp_path):
    """The figure of the issue: with a stub that replays the hand-written rewards as "generated",
    CEM's result is the hand-written run's (same seed)."""
    answers = tmp_path / "answers.json"
    answers.write_text(json.dumps({s: HAND_WRITTEN[s].code for s in STEPS}))
    shutil.copy(ROLLOUTS, tmp_path / "rollouts.json")
    rc = main(["reward-gen", "--llm-command", f"{STUB} replay {answers}", "--rollouts", str(tmp_path / "rollouts.json"),
               "--out", str(tmp_path / "replay.json"), "--no-cache", "--step", "grasp_handle"])
    assert rc == 0
    reps = []
    for extra in ([], ["--rewards", str(tmp_path / "replay.json")]):
        report = tmp_path / f"cem{len(reps)}.json"
        assert main(["cem", "--step", "grasp_handle", "--world", "library", "--seed", "1", "--m", "3", "--k", "1",
                     "--iters", "2", "--validation-scenes", "0", "--rollout-workers", "0", "--report", str(report),
                     "--no-progress", *extra]) == 0
        reps.append(json.loads(report.read_text()))
    hand, replay = reps
    assert hand["rewards"] == {"source": "hand-written"} and replay["rewards"]["source"] == "generated"
    for k in ("mean_final", "mean_prior", "return_prior", "return_final", "return_basis", "accepted"):
        assert hand[k] == replay[k], k
