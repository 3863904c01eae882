"""``roboseek cem``, ``roboseek eval`` and ``roboseek pipeline``: reports, videos, bad input."""

import json

import pytest

import roboseek_ms  # noqa: F401
from roboseek_ms.cem.step import CemCmd
from roboseek_ms.cli import main
from roboseek_ms.eval.task import EvalCmd, load_attention
from roboseek_ms.pipeline import PipelineCmd

STEPS = ["grasp_handle", "open_drawer", "grasp_banana", "place_banana", "close_drawer"]


def test_bad_configs_fail_before_any_work():
    with pytest.raises(ValueError, match=r"k=5 elites > m=3"):
        CemCmd(m=3, k=5)
    with pytest.raises(ValueError, match=r"--prior-noise must be >= 0"):
        CemCmd(prior_noise=-0.01)
    with pytest.raises(ValueError, match=r"unknown method 'rekep'.*roboseek"):
        EvalCmd(method="rekep")
    with pytest.raises(ValueError, match=r"--trials must be >= 1"):
        EvalCmd(trials=0)
    with pytest.raises(ValueError, match=r"unknown task 'Oven'.*DrawerPlacing"):
        PipelineCmd(task="Oven")
    with pytest.raises(ValueError, match=r"DrawerPlacing runs on \['kinova_gen3'\], got 'piper'"):
        PipelineCmd(robot="piper")


def test_attention_files_are_checked(tmp_path):
    good = tmp_path / "a.json"
    good.write_text(json.dumps({"steps": {"grasp_handle": {"residual_in_keypoint_frame": [0.0, 0.01, 0.0]}}}))
    assert load_attention(good, STEPS) == {"grasp_handle": [0.0, 0.01, 0.0]}
    report = tmp_path / "cem.json"
    report.write_text(json.dumps({"step": "open_drawer", "residual_in_keypoint_frame": [0, 0, 0.002]}))
    assert load_attention(report, STEPS) == {"open_drawer": [0.0, 0.0, 0.002]}
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"steps": {"open_oven": {"residual_in_keypoint_frame": [0, 0, 0]}}}))
    with pytest.raises(KeyError, match=r"bad.json: field 'steps.open_oven': unknown step.*grasp_handle"):
        load_attention(bad, STEPS)
    bad.write_text(json.dumps({"steps": {"grasp_handle": {"residual_in_keypoint_frame": [0, "x"]}}}))
    with pytest.raises(ValueError, match=r"steps.grasp_handle.residual_in_keypoint_frame' must be 3 finite"):
        load_attention(bad, STEPS)
    bad.write_text("{}")
    with pytest.raises(ValueError, match=r"neither an attention file"):
        load_attention(bad, STEPS)
    with pytest.raises(ValueError, match=r"missing"):
        load_attention(tmp_path / "none.json", STEPS)


def test_cem_command_rejects_an_unknown_step_and_writes_nothing(tmp_path, capsys):
    report = tmp_path / "r.json"
    rc = main(["cem", "--step", "open_oven", "--report", str(report)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "unknown step 'open_oven'" in err and "grasp_handle" in err
    assert not report.exists() and list(tmp_path.iterdir()) == []


def test_cem_command_writes_its_report_and_history(tmp_path):
    report = tmp_path / "cem.json"
    rc = main(["cem", "--step", "grasp_handle", "--prior-noise", "0.02", "--seed", "1", "--m", "3", "--k", "1",
               "--iters", "1", "--reacher", "ik", "--report", str(report), "--no-progress"])
    assert rc == 0
    rep = json.loads(report.read_text())
    for key in ("reward_prior", "reward_final", "success_prior", "success_final", "keypoint_error_prior_m",
                "keypoint_error_final_m", "iterations", "rollouts"):
        assert key in rep, key
    assert rep["iterations"] == 1 and rep["rollouts"] == 3 + 3
    from roboseek_ms.cem.pool import auto_workers

    assert rep["rollout_workers"] == auto_workers(-1, 3)
    w = rep["reach_gap_weight"]
    assert rep["return_final"] == pytest.approx(rep["reward_final"] - w * rep["reach_gap_final_m"], abs=1e-6)
    assert rep["return_prior"] == pytest.approx(rep["reward_prior"] - w * rep["reach_gap_prior_m"], abs=1e-6)
    assert rep["return_keypoint"] == pytest.approx(rep["reward_keypoint"] - w * rep["reach_gap_keypoint_m"], abs=1e-6)
    assert 0.0 < rep["keypoint_error_prior_m"] < 0.15
    assert (tmp_path / "cem.history.json").exists() and (tmp_path / "cem.history.png").stat().st_size > 1000
    hist = json.loads((tmp_path / "cem.history.json").read_text())
    assert len(hist["history"]) == 1


def test_cem_on_a_pull_step_uses_the_task_reward_alone(tmp_path):
    """The reach gap counts on grasp steps only: on open_drawer (closed throughout) CEM's return
    is the step's reward, for the candidates and for the judged points."""
    report = tmp_path / "cem.json"
    rc = main(["cem", "--step", "open_drawer", "--prior-noise", "0.02", "--seed", "2", "--m", "2", "--k", "1",
               "--iters", "1", "--reacher", "ik", "--report", str(report), "--no-progress"])
    assert rc == 0
    rep = json.loads(report.read_text())
    assert rep["reach_gap_weight"] == 0.0
    for who in ("prior", "final", "keypoint"):
        assert rep[f"return_{who}"] == pytest.approx(rep[f"reward_{who}"], abs=1e-9), who
    hist = json.loads((tmp_path / "cem.history.json").read_text())["history"][0]
    assert rep["return_prior"] != pytest.approx(0.0) and len(hist["returns"]) == 2


@pytest.mark.render
def test_eval_command_reports_trials_and_renders_a_video(tmp_path):
    report = tmp_path / "eval.json"
    rc = main(["eval", "--world", "proxy-real", "--trials", "1", "--seed", "10000", "--reacher", "ik",
               "--report", str(report), "--video", str(tmp_path / "videos"), "--no-progress"])
    assert rc == 0
    rep = json.loads(report.read_text())
    assert rep["world"] == "proxy-real" and rep["method"] == "roboseek" and rep["trials_run"] == 1
    assert set(rep["step_success"]) == set(STEPS) and 0.0 <= rep["success_rate"] <= 1.0
    assert rep["perception_noise_m"] == pytest.approx(0.002)
    t = rep["trials"][0]
    assert t["seed"] == 10000 and t["control_steps"] > 100 and isinstance(t["success"], bool)
    video = tmp_path / "videos" / "proxy-real_trial_000.mp4"
    assert video.exists() and video.stat().st_size > 10_000
    assert [p.name for p in (tmp_path / "videos").iterdir()] == [video.name], "no temporary files left"


@pytest.mark.slow
@pytest.mark.render
def test_pipeline_on_a_tiny_budget(tmp_path, capsys):
    """Captures, reconstruction, CEM on one step, one trial per world with videos (~3 min)."""
    out = tmp_path / "run"
    rc = main(["pipeline", "--out", str(out), "--no-finetune", "--views", "8", "--capture-size", "320", "240",
               "--cem-steps", "grasp_handle", "--cem-m", "2", "--cem-k", "1", "--cem-iters", "1", "--trials", "1",
               "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "RoboSeek pipeline: DrawerPlacing with kinova_gen3" in printed and "eval proxy-real" in printed
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["stages"]) >= {"capture", "reconstruct", "finetune", "cem", "eval_sim", "eval_proxy-real"}
    assert rep["stages"]["reconstruct"]["drawer_joint"] == "prismatic"
    for obj in ("drawer_cabinet", "banana"):
        assert (out / "packages" / obj / "asset.json").exists()
    att = json.loads((out / "attention.json").read_text())
    assert list(att["steps"]) == ["grasp_handle"] and len(att["steps"]["grasp_handle"]["residual_in_keypoint_frame"]) == 3
    c = rep["cem"]["grasp_handle"]
    assert c["iterations"] == 1 and c["rollouts"] == 2 + 3
    assert c["accepted"] == (c["return_final"] >= c["return_keypoint"] + 0.01)
    from roboseek_ms.cem.pool import auto_workers

    assert rep["stages"]["cem"]["rollout_workers"] == auto_workers(-1, 2)  # shared with worker processes
    assert (out / "cem" / "grasp_handle.history.png").exists()
    for world in ("sim", "proxy-real"):
        ev = json.loads((out / f"eval_{world}.json").read_text())
        assert ev["world"] == world and ev["trials_run"] == 1 and set(ev["step_success"]) == set(STEPS)
        assert (out / "videos" / f"{world}_trial_000.mp4").stat().st_size > 10_000
    sim = json.loads((out / "eval_sim.json").read_text())
    assert sim["world_params"]["packages"]["banana"] == str(out / "packages" / "banana"), "sim uses the reconstruction"
