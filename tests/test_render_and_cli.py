"""Offscreen video and the ``roboseek`` command, run as a user would (subprocesses)."""

import os
import subprocess
import sys

import numpy as np
import pytest

from roboseek_ms.tasks.registry import env_ids

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
ROBOSEEK = [sys.executable, "-m", "roboseek_ms.cli"]


def run(args, env=None, timeout=600):
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=env or ENV, stdin=subprocess.DEVNULL)


@pytest.mark.render
@pytest.mark.parametrize("uid", ["kinova_gen3", "piper"])
def test_render_writes_a_video_with_frames_that_are_not_blank(tmp_path, uid):
    import imageio.v3 as iio

    out = tmp_path / f"{uid}.mp4"
    r = run(ROBOSEEK + ["render", "--env", "roboseek_ms:RoboSeek-Reach-v1", "--robot", uid,
                        "--out", str(out), "--max-steps", "15"])
    assert r.returncode == 0, r.stderr[-2000:]
    assert out.exists() and "wrote" in r.stdout
    frames = iio.imread(out)
    assert frames.shape[0] >= 15 and frames.shape[1:] == (512, 512, 3)
    first, last = frames[0].astype(float), frames[-1].astype(float)
    assert first.std() > 20, "first frame is flat"
    # the robot moved: a visible part of the image changed between the first and the last frame
    changed = (np.abs(first - last).max(-1) > 30).mean()
    assert changed > 0.002, changed
    assert not list(tmp_path.glob(".render-*")), "temporary folder left behind"


@pytest.mark.render
def test_demo_renders_both_robots_and_writes_its_report(tmp_path):
    import json

    r = run(ROBOSEEK + ["demo", "--out-dir", str(tmp_path), "--episodes", "1", "--max-steps", "8",
                        "--report", str(tmp_path / "demo.json")])
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((tmp_path / "demo.json").read_text())
    robots = {v["robot"] for v in rep["videos"]}
    assert robots == {"kinova_gen3", "piper"}
    for v in rep["videos"]:
        assert v["frames"] >= 8 and (tmp_path / f"reach_{v['robot']}_{v['policy']}.mp4").exists()


@pytest.mark.render
def test_maniskill_demo_tool_runs_our_id(tmp_path):
    r = run([sys.executable, "-m", "mani_skill.examples.demo_random_action", "-e", "roboseek_ms:RoboSeek-Reach-v1",
             "-r", "piper", "--quiet", "--record-dir", str(tmp_path)])
    assert r.returncode == 0, r.stderr[-2000:]
    assert list(tmp_path.rglob("*.mp4")), "no video recorded"


@pytest.mark.parametrize(
    "args,message",
    [
        (["render", "--robot", "ur5"], "unknown robot uid 'ur5'; valid: ['kinova_gen3', 'piper']"),
        # every registered id, in order (the registry's; Reach and the tasks among them)
        (["render", "--env", "Nope-v1"], f"unknown env id 'Nope-v1'; valid: {env_ids()}"),
        (["render", "--policy", "magic"], "unknown policy 'magic'"),
        (["render", "--out", "video.avi"], "--out must name an .mp4 file"),
    ],
)
def test_bad_input_gets_a_clear_error(tmp_path, args, message):
    r = run(ROBOSEEK + args + ([] if "--out" in args else ["--out", str(tmp_path / "x.mp4")]))
    assert r.returncode == 2, (r.returncode, r.stderr[-1000:])
    assert message in r.stderr
    assert not (tmp_path / "x.mp4").exists()


def test_no_vulkan_device_gets_one_line_saying_what_to_install(tmp_path):
    env = {**ENV, "VK_ICD_FILENAMES": str(tmp_path / "no-such-icd.json")}
    r = run(ROBOSEEK + ["check"], env=env)
    assert r.returncode == 1
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and "WARNING" not in ln]
    assert len(lines) == 1, r.stderr
    assert "mesa-vulkan-drivers" in lines[0] and "libvulkan1" in lines[0]
    r = run(ROBOSEEK + ["render", "--out", str(tmp_path / "v.mp4")], env=env)
    assert r.returncode == 3 and "mesa-vulkan-drivers" in r.stderr
    assert not (tmp_path / "v.mp4").exists()


@pytest.mark.render
def test_check_finds_the_render_device():
    r = run(ROBOSEEK + ["check"])
    assert r.returncode == 0, r.stderr
    assert "render device OK" in r.stdout


def test_help_lists_the_subcommands():
    r = run(ROBOSEEK + ["--help"])
    assert r.returncode == 0
    for sub in ("render", "demo", "check"):
        assert sub in r.stdout
