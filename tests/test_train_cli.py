"""``roboseek train`` and ``roboseek eval-actuator`` end to end, in subprocesses, tiny budgets."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

ROBOSEEK = [sys.executable, "-m", "roboseek_ms.cli"]


def run(args, timeout=900):
    return subprocess.run(ROBOSEEK + args, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def test_train_on_the_twin_then_resume_then_eval(tmp_path):
    out = tmp_path / "run"
    common = ["train", "--robot", "piper", "--backend", "twin", "--num-envs", "16", "--num-steps", "8",
              "--arch", "mlp", "--out", str(out), "--save-every", "1", "--no-progress"]
    r = run(common + ["--total-steps", "256"])
    assert r.returncode == 0, r.stderr[-3000:]
    assert "trained piper on twin" in r.stdout
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["git_revision"] and cfg["runner"]["total_steps"] == 256
    assert list(out.glob("events.out.tfevents.*")), "no TensorBoard log"
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["iteration"] == 2 and state["global_step"] == 256
    # the space it trained on, for the executor's reacher (the default Reach space of the Piper)
    from roboseek_ms.tasks.reach import DEFAULT_ATTENTION_SPACES

    assert state["attention_spaces"][0]["center_pos"] == list(DEFAULT_ATTENTION_SPACES["piper"].center_pos)
    assert "reward_terms/dist" in state["history"][-1] and "curriculum/w_ori" in state["history"][-1]
    r = run(common + ["--total-steps", "512", "--resume"])
    assert r.returncode == 0, r.stderr[-3000:]
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["iteration"] == 4 and state["global_step"] == 512
    report = tmp_path / "eval.json"
    r = run(["eval-actuator", "--robot", "piper", "--checkpoint", str(out / "checkpoint.pt"), "--backend", "twin",
             "--episodes", "8", "--num-envs", "4", "--seed", "10001", "--report", str(report), "--no-progress"])
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads(report.read_text())
    for key in ("success_rate", "position_error_median_m", "orientation_error_median_rad", "episodes", "seed",
                "checkpoint"):
        assert key in rep, key
    assert rep["episodes"] == 8 and rep["seed"] == 10001 and len(rep["trials"]) == 8
    # the report's figures are its trials', and each trial's success is its errors within 1 cm /
    # 0.1 rad (this 512-step policy: measured 0 of 8, median 71 mm; the IK expert on the same
    # seed 8 of 8, sub-millimetre: test_eval_actuator_judges_the_ik_expert_as_the_reference)
    trials = rep["trials"]
    assert rep["success_rate"] == pytest.approx(sum(t["success"] for t in trials) / 8)
    assert rep["reached_rate"] == pytest.approx(sum(t["reached"] for t in trials) / 8)
    assert rep["position_error_median_m"] == pytest.approx(float(np.median([t["position_error_m"] for t in trials])))
    for t in trials:
        within = t["position_error_m"] <= rep["success_pos_tol_m"] and t["orientation_error_rad"] <= rep["success_rot_tol_rad"]
        assert t["success"] == within, t
    # reach and hold by default: every episode runs its full length, judged at its last step
    assert all(t["steps"] == 100 for t in rep["trials"]), [t["steps"] for t in rep["trials"]]
    assert all(t["reached"] or not t["success"] for t in rep["trials"])
    assert rep["reached_rate"] >= rep["success_rate"] and "hold" in rep["judged_at"]
    r = run(["eval-actuator", "--robot", "piper", "--checkpoint", str(out / "checkpoint.pt"), "--backend", "twin",
             "--episodes", "8", "--num-envs", "4", "--seed", "10001", "--report", str(report), "--no-progress",
             "--stop-at-success", "--max-episode-steps", "30"])
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads(report.read_text())
    assert all(t["steps"] <= 30 for t in rep["trials"]) and rep["judged_at"] == "first success"
    assert all(t["reached"] or not t["success"] for t in rep["trials"])


def test_train_and_eval_in_maniskill_physics(tmp_path):
    """The CPU vector env path: a few PPO iterations on physx_cpu, then a judged episode."""
    out = tmp_path / "run"
    r = run(["train", "--robot", "piper", "--backend", "cpu", "--num-envs", "2", "--num-workers", "1",
             "--num-steps", "8", "--num-minibatches", "2", "--total-steps", "32", "--arch", "mlp",
             "--out", str(out), "--no-progress"])
    assert r.returncode == 0, r.stderr[-3000:]
    assert "trained piper on cpu (2 envs): 32 steps" in r.stdout
    report = tmp_path / "eval.json"
    r = run(["eval-actuator", "--robot", "piper", "--checkpoint", str(out / "checkpoint.pt"), "--episodes", "2",
             "--num-envs", "2", "--num-workers", "1", "--max-episode-steps", "10", "--report", str(report),
             "--no-progress"])
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads(report.read_text())
    assert rep["world"] == "maniskill" and rep["episodes"] == 2
    assert all(t["steps"] == 10 or t["success"] for t in rep["trials"])


def test_dagger_snapshots_for_learning_curves(tmp_path):
    """``--snapshot-every`` saves loadable weights at each mark of environment steps, indexed with
    their steps and wall time; the last one is the final checkpoint's weights."""
    from roboseek_ms.policy.checkpoint import load_actuator
    from roboseek_ms.rl.train import TrainConfig, train

    out = tmp_path / "run"
    rep = train(TrainConfig(robot="piper", backend="twin", num_envs=16, num_steps=8, total_steps=512, arch="mlp",
                            finetune_method="dagger", snapshot_every=128, pretrain_batch=64, pretrain_updates=2,
                            out=out, progress=False))
    assert rep["global_step"] == 512
    index = json.loads((out / "snapshots" / "snapshots.json").read_text())
    steps = [s["env_steps"] for s in index["snapshots"]]
    assert steps == [128, 256, 384, 512], steps
    walls = [s["wall_time_s"] for s in index["snapshots"]]
    assert walls == sorted(walls) and walls[0] > 0
    first, _ = load_actuator(out / "snapshots" / index["snapshots"][0]["path"])
    last, _ = load_actuator(out / "snapshots" / index["snapshots"][-1]["path"])
    final, _ = load_actuator(out / "checkpoint.pt")
    sd_first, sd_last, sd_final = first.state_dict(), last.state_dict(), final.state_dict()
    assert all(torch.equal(sd_last[k], sd_final[k]) for k in sd_final)
    assert any(not torch.equal(sd_first[k], sd_last[k]) for k in sd_last), "the weights learned between snapshots"
    with pytest.raises(ValueError, match="--snapshot-every"):
        TrainConfig(robot="piper", snapshot_every=128)  # PPO keeps its own checkpoints


def test_eval_actuator_judges_the_ik_expert_as_the_reference():
    from roboseek_ms.eval.actuator import EvalActuatorConfig, evaluate_actuator

    rep = evaluate_actuator(EvalActuatorConfig(robot="piper", backend="twin", episodes=8, num_envs=4, expert=True,
                                               progress=False))
    assert rep["checkpoint"] == "IK expert" and rep["episodes"] == 8
    # the teacher holds the keypoint (measured: all 8, sub-millimetre)
    assert rep["success_rate"] >= 0.75 and rep["position_error_median_m"] < 0.005, rep["success_rate"]


@pytest.mark.parametrize(
    "args,message",
    [
        (["train", "--robot", "ur5"], "unknown robot uid 'ur5'"),
        (["train", "--backend", "tpu"], "unknown 'tpu'"),
        (["train", "--resume", "--out", "/nonexistent/run"], "no checkpoint at"),
        (["eval-actuator", "--checkpoint", "/nonexistent/x.pt"], "does not exist"),
    ],
)
def test_bad_training_input_gets_a_clear_error(args, message):
    r = run(args)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert message in r.stderr


def test_packaged_actuators_load_and_are_judged_by_default(tmp_path):
    from roboseek_ms.policy.checkpoint import PACKAGED_DIR, load_actuator

    packaged = sorted(PACKAGED_DIR.glob("actuator_*.pt"))
    assert packaged, "no packaged actuator"
    for path in packaged:
        uid = path.stem.removeprefix("actuator_")
        policy, meta = load_actuator(path)
        assert policy.cfg.arch == "transformer" and meta["robot"] == uid
        assert (PACKAGED_DIR / f"actuator_{uid}.md").exists(), "model card missing"
        assert meta["evaluation"]["episodes"] >= 100
    uid = packaged[0].stem.removeprefix("actuator_")
    report = tmp_path / "eval.json"
    r = run(["eval-actuator", "--robot", uid, "--episodes", "2", "--num-envs", "2", "--num-workers", "1",
             "--max-episode-steps", "20", "--report", str(report), "--no-progress"])
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(report.read_text())["checkpoint"].endswith(f"actuator_{uid}.pt")


@pytest.mark.slow
@pytest.mark.parametrize("uid", ["kinova_gen3", "piper"])
def test_packaged_actuators_reach_held_out_keypoints_in_physics(uid):
    """Each packaged actuator measured anew (not its stored figures) by eval-actuator's code path
    on 50 held-out keypoints in ManiSkill physics (physx_cpu, reach and hold: judged at the last
    of 100 steps), seed 30000: neither a training seed (small ones) nor the model card's
    evaluation seed (10000). Measured on the 2-core machine: kinova_gen3 49 of 50 (98 %, median
    2.4 mm; the one miss 11.2 mm), 143 s; piper 50 of 50 (median 0.8 mm), 95 s. At least 95 %:
    the cards' 500-keypoint figures (98.4 % and 99.2 %) less a margin for 50 keypoints."""
    from roboseek_ms.eval.actuator import EvalActuatorConfig, evaluate_actuator

    rep = evaluate_actuator(EvalActuatorConfig(robot=uid, episodes=50, seed=30_000, backend="cpu", num_envs=4,
                                               num_workers=1, progress=False))
    assert rep["world"] == "maniskill" and rep["episodes"] == 50 and rep["checkpoint"].endswith(f"actuator_{uid}.pt")
    assert rep["success_rate"] >= 0.95, (rep["success_rate"], rep["position_error_median_m"],
                                         [t for t in rep["trials"] if not t["success"]])


def test_packaging_an_actuator_writes_weights_and_a_model_card(tmp_path):
    import json as _json

    from roboseek_ms.policy.actor_critic import ActorCritic, ActuatorConfig
    from roboseek_ms.policy.checkpoint import load_actuator
    from roboseek_ms.policy.package import PackageActuator, package_actuator

    cfg = ActuatorConfig(num_joints=6, embed_dim=12, num_layers=1, ff_dim=24, relative_keypoint=True)
    ckpt = tmp_path / "ck.pt"
    torch.save({"actuator_config": cfg.as_dict(), "policy": ActorCritic(cfg).state_dict(), "robot": "piper"}, ckpt)
    ev = {"world": "maniskill", "checkpoint": str(ckpt), "success_rate": 0.99, "reached_rate": 1.0,
          "position_error_median_m": 0.002, "position_error_p90_m": 0.004, "orientation_error_median_rad": 0.01,
          "episodes": 500, "seed": 10000, "config": {"max_episode_steps": 100, "stop_at_success": False}}
    report = tmp_path / "ev.json"
    report.write_text(_json.dumps(ev))
    dest = tmp_path / "pkg"
    path = package_actuator(PackageActuator(robot="piper", checkpoint=ckpt, eval_report=report, command="x"), dest)
    policy, meta = load_actuator(path)
    assert policy.cfg.relative_keypoint and meta["evaluation"]["episodes"] == 500
    card = (dest / "actuator_piper.md").read_text()
    assert "reach and hold" in card and "99.0 %" in card and "2.0 mm" in card
    assert sorted(p.name for p in dest.iterdir()) == ["actuator_piper.md", "actuator_piper.pt"]
    report.write_text(_json.dumps(dict(ev, world="twin")))
    with pytest.raises(ValueError, match="field 'world'"):
        package_actuator(PackageActuator(robot="piper", checkpoint=ckpt, eval_report=report), tmp_path / "pkg2")
