"""``roboseek cem``, ``roboseek eval`` and ``roboseek pipeline``: configs, files, reports."""

import json
import time

import pytest

import roboseek_ms  # noqa: F401
from roboseek_ms.cli import main
from roboseek_ms.eval.pipeline import PipelineCmd
from roboseek_ms.eval.task import EvalCmd
from roboseek_ms.keypoints.attention_file import read_attention
from roboseek_ms.loop.commands import CemCmd

STEPS = ["grasp_handle", "open_drawer", "grasp_banana", "place_banana", "close_drawer"]


def test_bad_configs_fail_before_any_work():
    with pytest.raises(ValueError, match=r"k=5 elites > m=3"):
        CemCmd(m=3, k=5)
    with pytest.raises(ValueError, match=r"--pixel-noise must be >= 0"):
        CemCmd(pixel_noise=-1.0)
    with pytest.raises(ValueError, match=r"--world proxy-real: CEM refines in the sim world.*never trained on"):
        CemCmd(world="proxy-real")
    with pytest.raises(ValueError, match=r"unknown method 'voxposer'.*iker.*planner.*rekep.*roboseek"):
        EvalCmd(method="voxposer")
    with pytest.raises(ValueError, match=r"unknown world 'real'"):
        EvalCmd(world="real")
    with pytest.raises(ValueError, match=r"--trials must be >= 1"):
        EvalCmd(trials=0)
    with pytest.raises(ValueError, match=r"unknown task 'Oven'.*DrawerPlacing"):
        PipelineCmd(task="Oven")
    with pytest.raises(ValueError, match=r"DrawerPlacing runs on \['kinova_gen3'\], got 'piper'"):
        PipelineCmd(robot="piper")


def test_attention_files_are_checked(tmp_path):
    good = tmp_path / "a.json"
    good.write_text(json.dumps({"steps": {"grasp_handle": {"residual_in_keypoint_frame": [0.0, 0.01, 0.0]},
                                          "open_drawer": {"offset": {"position": [0, 0, -0.14], "quat": [1, 0, 0, 0]}}}}))
    res, off = read_attention(good, STEPS)
    assert res == {"grasp_handle": [0.0, 0.01, 0.0]}
    assert off == {"open_drawer": ([0.0, 0.0, -0.14], [1.0, 0.0, 0.0, 0.0])}
    v1 = tmp_path / "v1.json"  # the first stage's format: residuals only
    v1.write_text(json.dumps({"format": "roboseek-attention/1", "steps": {"open_drawer": {"residual_in_keypoint_frame": [0, 0, 0.002]}}}))
    assert read_attention(v1, STEPS) == ({"open_drawer": [0.0, 0.0, 0.002]}, {})
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"steps": {"open_oven": {"residual_in_keypoint_frame": [0, 0, 0]}}}))
    with pytest.raises(KeyError, match=r"bad.json: field 'steps.open_oven': unknown step.*grasp_handle"):
        read_attention(bad, STEPS)
    bad.write_text(json.dumps({"steps": {"grasp_handle": {"residual_in_keypoint_frame": [0, "x"]}}}))
    with pytest.raises(ValueError, match=r"steps.grasp_handle.residual_in_keypoint_frame' must be 3 finite"):
        read_attention(bad, STEPS)
    bad.write_text(json.dumps({"steps": {"open_drawer": {"offset": {"position": [0, 0]}}}}))
    with pytest.raises(ValueError, match=r"steps.open_drawer.offset' must hold"):
        read_attention(bad, STEPS)
    bad.write_text("{}")
    with pytest.raises(ValueError, match=r"neither an attention file"):
        read_attention(bad, STEPS)
    with pytest.raises(ValueError, match=r"missing"):
        read_attention(tmp_path / "none.json", STEPS)


def test_an_attention_file_names_its_packages_relative_to_itself(tmp_path):
    from roboseek_ms.keypoints.attention_file import read_attention_packages

    (tmp_path / "packages").mkdir()
    f = tmp_path / "attention.json"
    f.write_text(json.dumps({"packages": "packages", "steps": {}}))
    assert read_attention_packages(f) == str(tmp_path / "packages")
    f.write_text(json.dumps({"packages": str(tmp_path / "packages"), "steps": {}}))
    assert read_attention_packages(f) == str(tmp_path / "packages")
    f.write_text(json.dumps({"packages": "gone", "steps": {}}))
    with pytest.raises(FileNotFoundError, match=r"attention.json: field 'packages' names .*gone.*not a folder"):
        read_attention_packages(f)
    f.write_text(json.dumps({"steps": {}}))
    assert read_attention_packages(f) is None


def test_the_sim_world_without_packages_is_an_error_naming_them(capsys):
    rc = main(["cem", "--step", "grasp_handle", "--world", "sim", "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "the sim world is built from reconstructed packages" in err and "'drawer_cabinet'" in err and "library" in err


def test_cem_command_rejects_an_unknown_step_and_writes_nothing(tmp_path, capsys):
    report = tmp_path / "r.json"
    rc = main(["cem", "--step", "open_oven", "--world", "library", "--report", str(report)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "unknown step 'open_oven'" in err and "grasp_handle" in err
    assert not report.exists() and list(tmp_path.iterdir()) == []


def test_cem_command_writes_its_report_and_history(tmp_path):
    report = tmp_path / "cem.json"
    rc = main(["cem", "--step", "grasp_handle", "--world", "library", "--seed", "1", "--m", "3", "--k", "1",
               "--iters", "1", "--reacher", "ik", "--report", str(report), "--no-progress"])
    assert rc == 0
    rep = json.loads(report.read_text())
    assert rep["source"] == "perceived" and rep["iterations"] == 1 and rep["rollouts"] == 3 + 3 * 3
    from roboseek_ms.cem.pool import auto_workers

    assert rep["rollout_workers"] == auto_workers(-1, 3)
    w = rep["reach_gap_weight"]
    for who in ("prior", "final", "basis"):
        assert rep[f"return_{who}"] == pytest.approx(rep[f"reward_{who}"] - w * rep[f"reach_gap_{who}_m"], abs=1e-6)
    # kept only where it beats the unrefined keypoint in CEM's scene and in the validation scenes
    if rep["return_final"] < rep["return_basis"] + 0.01:
        assert not rep["accepted"] and rep["validation"] is None
    if rep["accepted"]:
        v = rep["validation"]
        assert v["seeds"] == [2, 3] and v["return_refined"] >= v["return_unrefined"] + 0.01
    else:
        assert rep["residual_in_keypoint_frame"] == [0.0, 0.0, 0.0]
    assert len(rep["residual_in_keypoint_frame"]) == 3
    assert (tmp_path / "cem.history.json").exists() and (tmp_path / "cem.history.png").stat().st_size > 1000


def test_cem_on_a_derived_pull_step_refines_its_offset(tmp_path):
    """open_drawer is derived (a pull in the handle grasp's frame): CEM's mean starts at the
    task's nominal offset and its return is the task reward alone (no reach gap)."""
    report = tmp_path / "cem.json"
    rc = main(["cem", "--step", "open_drawer", "--world", "library", "--seed", "2", "--m", "2", "--k", "1",
               "--iters", "1", "--reacher", "ik", "--report", str(report), "--no-progress"])
    assert rc == 0
    rep = json.loads(report.read_text())
    assert rep["reach_gap_weight"] == 0.0 and rep["source"] == "derived"
    for who in ("prior", "final"):
        assert rep[f"return_{who}"] == pytest.approx(rep[f"reward_{who}"], abs=1e-9), who
    # the nominal pull opens the drawer (its reward is the opening, m): not a number near 0
    assert rep["reward_prior"] > 0.1
    assert len(rep["offset"]["position"]) == 3


@pytest.mark.render
def test_eval_command_reports_trials_keypoint_errors_and_renders_a_video(tmp_path):
    report = tmp_path / "eval.json"
    rc = main(["eval", "--world", "proxy-real", "--method", "planner", "--trials", "1", "--seed", "10000",
               "--report", str(report), "--video", str(tmp_path / "videos"), "--no-progress"])
    assert rc == 0
    rep = json.loads(report.read_text())
    assert rep["world"] == "proxy-real" and rep["method"] == "planner" and rep["trials_run"] == 1
    # measured: the planner under the boundary succeeds on seed 10000 (all five steps in order)
    assert rep["success_rate"] == 1.0 and rep["step_success"]["close_drawer"] == 1.0
    assert set(rep["keypoint_error_m"]) == set(STEPS)
    assert all(v["median"] < 0.08 for v in rep["keypoint_error_m"].values()), rep["keypoint_error_m"]
    t = rep["trials"][0]
    assert t["seed"] == 10000 and t["control_steps"] > 100 and t["world_draw"]["physics"]["latency_steps"][0] in (1, 2, 3)
    assert set(t["perceived"]) == {"grasp_handle", "grasp_banana"}
    video = tmp_path / "videos" / "planner_proxy-real_trial_000.mp4"
    assert video.exists() and video.stat().st_size > 10_000
    assert [p.name for p in (tmp_path / "videos").iterdir()] == [video.name], "no temporary files left"


def test_pipeline_refuses_a_folder_of_something_else(tmp_path, capsys):
    out = tmp_path / "mine"
    (out / "captures" / "banana").mkdir(parents=True)
    (out / "captures" / "banana" / "cameras.json").write_text("a real capture")
    t = time.time()
    assert main(["pipeline", "--out", str(out), "--no-progress"]) == 2
    assert time.time() - t < 10
    assert "holds files and no pipeline.json of an earlier pipeline run; pass --overwrite" in capsys.readouterr().err
    assert (out / "captures" / "banana" / "cameras.json").read_text() == "a real capture"
    assert sorted(p.name for p in out.iterdir()) == ["captures"]


@pytest.mark.slow
@pytest.mark.render
def test_pipeline_on_a_tiny_budget(tmp_path, capsys):
    """Captures, reconstruction, CEM on one step, one trial per world with videos (~4 min). Twelve
    views: with eight, the two-state articulation fit once took the drawer's slide for a hinge
    (axis 2.6 degrees off) on a loaded machine; it is prismatic at 0.4-0.5 degrees with twelve."""
    out = tmp_path / "run"
    rc = main(["pipeline", "--out", str(out), "--views", "12", "--capture-size", "320", "240",
               "--cem-steps", "grasp_handle", "--cem-m", "2", "--cem-k", "1", "--cem-iters", "1", "--trials", "1",
               "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "RoboSeek pipeline: DrawerPlacing with kinova_gen3" in printed and "eval proxy-real" in printed
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["stages"]) >= {"capture", "reconstruct", "cem", "eval_sim", "eval_proxy-real"}
    assert rep["stages"]["reconstruct"]["drawer_cabinet_joint"] == "prismatic"
    for obj in ("drawer_cabinet", "banana"):
        assert (out / "packages" / obj / "asset.json").exists()
    att = json.loads((out / "attention.json").read_text())
    assert att["format"] == "roboseek-attention/2" and list(att["steps"]) == ["grasp_handle"]
    assert len(att["steps"]["grasp_handle"]["residual_in_keypoint_frame"]) == 3
    c = rep["cem"]["grasp_handle"]
    assert c["iterations"] == 1 and c["rollouts"] == 2 + 3 * 3
    if c["return_final"] < c["return_basis"] + 0.01:
        assert not c["accepted"]
    for world in ("sim", "proxy-real"):
        ev = json.loads((out / f"eval_{world}.json").read_text())
        assert ev["world"] == world and ev["trials_run"] == 1 and set(ev["step_success"]) == set(STEPS)
        assert (out / "videos" / f"roboseek_{world}_trial_000.mp4").stat().st_size > 10_000
    sim = json.loads((out / "eval_sim.json").read_text())
    assert sim["world_params"]["packages"]["banana"] == str(out / "packages" / "banana"), "sim uses the reconstruction"
    # the outcome, under the boundary: with the handle grasp refined in the reconstruction, the sim
    # trial opens the drawer and the proxy-real trial (seed 10000) does the whole task. (Since the
    # reconstruction is deterministic, this 12-view capture's drawer registers 5 cm off the seen
    # handle in that proxy-real view and is not used; the drawer opens short of open_drawer's
    # target there, and the banana still goes in; measured.)
    assert sim["step_success"]["open_drawer"] == 1.0, sim["trials"][0]["steps"]
    real = json.loads((out / "eval_proxy-real.json").read_text())
    assert real["success_rate"] == 1.0, real["trials"][0]["steps"]
