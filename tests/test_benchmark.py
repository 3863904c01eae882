"""``roboseek benchmark``: the store's resume after kill -9, tables from the store alone, Wilson
intervals against hand-worked values, the config hash, the failure causes."""

import csv
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from roboseek_ms.eval.benchmark import BenchmarkCmd, method_config, plan, run_benchmark
from roboseek_ms.eval.store import STORE_NAME, CellKey, StepInfo, Store, config_hash, step_rows, trial_failure_cause
from roboseek_ms.eval.tables import wilson

ROOT = Path(__file__).resolve().parents[1]
TASK = "RoboSeek-DrawerPlacing-v1"
STEPS = [StepInfo("grasp_handle", "open_then_close", 170), StepInfo("open_drawer", "closed", 80),
         StepInfo("grasp_banana", "open_then_close", 170), StepInfo("place_banana", "release", 130),
         StepInfo("close_drawer", "closed", 160)]


def _rec(success, held=False, control_steps=10):
    return {"success": success, "keypoint_error_m": 0.01, "control_steps": control_steps, "held": held,
            "actuator_fraction": None}


def _trial(seed, success, steps, error=None):
    return {"seed": seed, "success": success, "error": error, "steps": steps,
            "step_success": {k: v["success"] for k, v in steps.items()}, "perceived": {}, "control_steps": 100,
            "world_draw": {"physics": {}, "robot": {}}}


# ---------------------------------------------------------------- Wilson intervals
@pytest.mark.parametrize("k, n, lo, hi", [
    # worked by hand: centre = (p + z^2/2n) / (1 + z^2/n), half = z sqrt(p(1-p)/n + z^2/4n^2) / (1 + z^2/n), z = 1.95996
    (5, 10, 0.2366, 0.7634),   # centre 0.5, half 1.95996 * 0.18602 / 1.38415 = 0.26341
    (0, 10, 0.0, 0.2775),      # centre = half = 0.19207 / 1.38415 = 0.13877
    (1, 1, 0.2065, 1.0),       # centre 2.92073 / 4.84146 = 0.60327, half 1.95996 * 0.97998 / 4.84146 = 0.39674
    (8, 10, 0.4902, 0.9433),
    (16, 20, 0.5840, 0.9193),
])
def test_wilson_interval_against_hand_worked_values(k, n, lo, hi):
    got = wilson(k, n)
    assert got == pytest.approx((lo, hi), abs=6e-5)


def test_wilson_with_no_trials_is_the_whole_range():
    assert wilson(0, 0) == (0.0, 1.0)


# ---------------------------------------------------------------- config hash
def test_config_hash_follows_the_method_config_and_the_attention_file_content(tmp_path):
    a, b, a2 = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "copy_of_a.json"
    a.write_text('{"steps": {}}')
    b.write_text('{"steps": {"grasp_handle": {}}}')
    a2.write_text(a.read_text())
    out = tmp_path / "bench"

    def h(**kw):
        cfg = BenchmarkCmd(out=out, methods=("roboseek",), tasks=(TASK,), **kw)
        return config_hash(method_config(cfg, TASK, "roboseek", "proxy-real"))

    base = h(attention=a)
    assert h(attention=a) == base
    assert h(attention=a2) == base  # by content, not by path
    assert h(attention=b) != base
    assert h(attention=a, pixel_noise=8.0) != base
    assert h(attention=a, reacher="auto") != base
    assert h(attention=a, robot_gap=False) != base
    assert config_hash({"x": 1, "y": 2}) == config_hash({"y": 2, "x": 1})  # canonical JSON


# ---------------------------------------------------------------- failure causes and the store
def test_failure_causes_from_the_harness_record():
    steps = {"grasp_handle": _rec(True, held=True), "open_drawer": _rec(False, held=False),
             "grasp_banana": _rec(False, held=False), "place_banana": _rec(False, control_steps=130),
             "close_drawer": _rec(False)}
    rows = step_rows(STEPS, _trial(1, False, steps))
    assert [r["failure_cause"] for r in rows] == [None, "object_dropped", "grasp_missed", "timeout", "predicate_false"]
    # a perception failure at the third step: the robot never ran it nor the ones after
    t = _trial(2, False, {k: steps[k] for k in ("grasp_handle", "open_drawer")}, error="PerceptionFailure: no depth")
    rows = step_rows(STEPS, t)
    assert [r["failure_cause"] for r in rows][2:] == ["perception_failure", "not_run", "not_run"]
    assert trial_failure_cause(t, rows) == "object_dropped"
    every = {s.name: _rec(True, held=s.gripper == "open_then_close") for s in STEPS}
    assert trial_failure_cause(_trial(3, False, every), step_rows(STEPS, _trial(3, False, every))) == "undone"
    assert trial_failure_cause(_trial(4, True, every), step_rows(STEPS, _trial(4, True, every))) is None


def test_a_stored_seed_is_never_written_twice(tmp_path):
    key = CellKey(TASK, "kinova_gen3", "planner", "proxy-real", "full", "h" * 64)
    with Store(tmp_path / STORE_NAME) as s:
        cid = s.cell(key, {"method": "planner"})
        assert s.cell(key, {"method": "planner"}) == cid
        every = {x.name: _rec(True) for x in STEPS}
        assert s.add_trial(cid, key, None, "rev", STEPS, _trial(7, True, every), 1.0)
        assert not s.add_trial(cid, key, None, "rev", STEPS, _trial(7, False, every), 1.0)
        assert (s.count("trials"), s.count("steps")) == (1, 5)
        assert s.stored_seeds(cid) == {7}
    with pytest.raises(ValueError, match="variant"):
        CellKey(TASK, "kinova_gen3", "planner", "proxy-real", "wo-dr", "h")


# ---------------------------------------------------------------- tables from the store alone
def _fill(store: Store, method: str, world: str, outcomes: list[bool], variant: str = "full") -> None:
    key = CellKey(TASK, "kinova_gen3", method, world, variant, config_hash({"method": method, "world": world}))
    cid = store.cell(key, {"method": method})
    for i, ok in enumerate(outcomes):
        steps = {x.name: _rec(ok or j < 2, held=x.gripper == "open_then_close" and (ok or j < 2))
                 for j, x in enumerate(STEPS)}
        store.add_trial(cid, key, None, "rev", STEPS, _trial(100 + i, ok, steps), 0.5)


def test_tables_are_regenerated_from_the_store_alone(tmp_path):
    out = tmp_path / "bench"
    with Store(out / STORE_NAME) as s:
        _fill(s, "roboseek", "proxy-real", [True, True, True, False])
        _fill(s, "planner", "proxy-real", [True, False, False, False])
        _fill(s, "roboseek", "sim", [True, True])
    rep = run_benchmark(BenchmarkCmd(out=out, tables_only=True))  # nothing runs: the store alone
    assert rep["counts"] == {"cells": 3, "trials": 10, "steps": 50}
    t1 = list(csv.DictReader(open(out / "table1.csv")))
    assert [(r["task"], r["k"], r["n"], r["paper real (Table 1)"]) for r in t1] == [(TASK, "3", "4", "80 %")]
    assert float(t1[0]["ci_low"]) == pytest.approx(wilson(3, 4)[0], abs=1e-4)
    t2 = {(r["task"], r["column"]): r for r in csv.DictReader(open(out / "table2.csv"))}
    assert (t2[(TASK, "sim")]["k"], t2[(TASK, "sim")]["n"]) == ("2", "2")
    assert t2[(TASK, "proxy-real w/o DR")]["roboseek"].startswith("missing")
    assert t2[("RoboSeek-PourMilk-v1", "proxy-real")]["paper"] == "90 %"
    assert t2[("RoboSeek-PourMilk-v1", "proxy-real")]["roboseek"].startswith("missing")
    # Pour Milk is built, only not run here: the table says so, not that the task is not built
    assert t2[("RoboSeek-PourMilk-v1", "proxy-real")]["roboseek"] == "missing: no trials of this task and robot in the store"
    f5 = {(r["method"], r["step"]): r for r in csv.DictReader(open(out / "fig5.csv"))}
    assert (f5[("roboseek", "grasp_banana")]["successes"], f5[("roboseek", "grasp_banana")]["trials"]) == ("3", "4")
    assert (f5[("planner", "open_drawer")]["successes"], f5[("planner", "grasp_banana")]["successes"]) == ("4", "1")
    assert f5[("planner", "grasp_banana")]["failure causes"] == "grasp_missed 3"
    for name in ("table1", "table2", "fig5"):
        assert (out / f"{name}.png").stat().st_size > 1000
        assert "|" in (out / f"{name}.md").read_text()
    assert "missing" in (out / "tables.md").read_text()


def test_tables_only_without_a_store_says_so(tmp_path):
    with pytest.raises(FileNotFoundError, match="no benchmark store"):
        run_benchmark(BenchmarkCmd(out=tmp_path / "none", tables_only=True))


# ---------------------------------------------------------------- the command's refusals and plan
def _attention(path, variant=None, actuators=True):
    import json

    d = {"format": "roboseek-attention/2", "steps": {}}
    if actuators:
        ck = path.parent / f"{path.stem}_grasp_handle.pt"
        ck.write_bytes(b"weights")
        d["actuators"] = {"grasp_handle": ck.name}
        if variant is not None:
            d["actuator_variant"] = variant
    path.write_text(json.dumps(d))
    return path


def test_ablation_variants_need_an_attention_file_of_that_variant(tmp_path):
    with pytest.raises(ValueError, match="--attention-no-dr"):
        BenchmarkCmd(out=tmp_path, variants=("full", "no-dr"))
    with pytest.raises(ValueError, match="unknown variant"):
        BenchmarkCmd(out=tmp_path, variants=("wo-dr",))
    with pytest.raises(ValueError, match="packages-dir"):
        BenchmarkCmd(out=tmp_path, worlds=("sim",))
    full = _attention(tmp_path / "full.json", "full")
    with pytest.raises(ValueError, match="the 'full' variant, not 'no-dr'"):
        BenchmarkCmd(out=tmp_path, variants=("no-dr",), attention_no_dr=full)
    ik_only = _attention(tmp_path / "ik.json", actuators=False)
    with pytest.raises(ValueError, match="absent"):
        BenchmarkCmd(out=tmp_path, variants=("no-te",), attention_no_te=ik_only)
    with pytest.raises(FileNotFoundError, match="--attention-no-te"):
        BenchmarkCmd(out=tmp_path, variants=("no-te",), attention_no_te=tmp_path / "missing.json")


def test_ablation_cells_run_roboseek_alone_with_the_variants_actuators(tmp_path):
    full = _attention(tmp_path / "full.json", actuators=False)
    no_dr = _attention(tmp_path / "no_dr.json", "no-dr")
    no_te = _attention(tmp_path / "no_te.json", "no-te")
    cfg = BenchmarkCmd(out=tmp_path, tasks=(TASK,), methods=("planner", "roboseek"), variants=("full", "no-dr", "no-te"),
                       attention=full, attention_no_dr=no_dr, attention_no_te=no_te, trials=2)
    cells = {(c.key.method, c.key.variant): c for c in plan(cfg, log=lambda *_: None)}
    assert sorted(cells) == [("planner", "full"), ("roboseek", "full"), ("roboseek", "no-dr"), ("roboseek", "no-te")]
    assert cells["roboseek", "no-dr"].cmd.attention == no_dr and cells["roboseek", "no-dr"].cmd.reacher == "actuator"
    assert cells["roboseek", "no-te"].cmd.attention == no_te
    assert cells["roboseek", "full"].cmd.reacher == "ik" and cells["roboseek", "full"].cmd.attention == full
    hashes = {c.key.config_hash for c in cells.values()}
    assert len(hashes) == 4  # each variant's files and reacher are in its hash


def test_roboseek_drives_with_the_actuators_its_attention_file_names_unless_told_otherwise(tmp_path):
    """The default reacher is the attention file's: the per-step actuators a `--reacher actuator`
    pipeline trained (and CEM rolled out), IK for a file without them; resolved before hashing,
    so a cell's hash is the one the reacher named outright gives."""
    from roboseek_ms.eval.methods import RoboSeekMethod

    acts, ik_only = _attention(tmp_path / "acts.json", "full"), _attention(tmp_path / "ik.json", actuators=False)

    def cell(attention, **kw):
        cfg = BenchmarkCmd(out=tmp_path, tasks=(TASK,), methods=("planner", "roboseek"), attention=attention, **kw)
        return {c.key.method: c for c in plan(cfg, log=lambda *_: None)}

    assert cell(acts)["roboseek"].cmd.reacher == "actuator"
    assert cell(ik_only)["roboseek"].cmd.reacher == "ik"
    assert cell(acts, reacher="ik")["roboseek"].cmd.reacher == "ik"
    assert cell(acts)["roboseek"].key.config_hash == cell(acts, reacher="actuator")["roboseek"].key.config_hash
    assert cell(ik_only)["roboseek"].key.config_hash == cell(ik_only, reacher="ik")["roboseek"].key.config_hash
    assert cell(acts)["planner"].key.config_hash == cell(acts, reacher="ik")["planner"].key.config_hash
    # the method itself, as `roboseek eval` builds it
    m = RoboSeekMethod(attention=acts)
    m.prepare(TASK, "kinova_gen3", ["grasp_handle", "open_drawer", "grasp_banana", "place_banana", "close_drawer"])
    assert m.reacher_kind == "actuator" and set(m.step_actuators) == {"grasp_handle"}
    m = RoboSeekMethod(attention=ik_only)
    m.prepare(TASK, "kinova_gen3", ["grasp_handle", "open_drawer", "grasp_banana", "place_banana", "close_drawer"])
    assert m.reacher_kind == "ik" and m.step_actuators == {}


def test_quick_without_attention_skips_roboseek_with_a_line(tmp_path):
    lines = []
    cells = plan(BenchmarkCmd(out=tmp_path, quick=True), log=lines.append)
    assert [(c.key.task, c.key.method, c.key.world, c.cmd.trials) for c in cells] == [(TASK, "planner", "proxy-real", 3)]
    assert any("roboseek skipped" in x and "--attention" in x for x in lines)


# ---------------------------------------------------------------- kill -9 and resume
def _fake_env(tmp_path: Path) -> dict:
    """A real entry point for tests/fake_method.py (a dist-info on the path)."""
    dist = tmp_path / "site" / "roboseek_fake_method-0.0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: roboseek-fake-method\nVersion: 0.0\n")
    (dist / "entry_points.txt").write_text("[roboseek_ms.methods]\nfake = fake_method:FakeMethod\n")
    path = os.pathsep.join([str(ROOT), str(ROOT / "tests"), str(tmp_path / "site")])
    return {**os.environ, "PYTHONPATH": path, "FAKE_METHOD_DELAY": "1.5"}


def _bench(out: Path, env: dict, trials: int, *extra: str) -> list[str]:
    return [sys.executable, "-m", "roboseek_ms.cli", "benchmark", "--out", str(out), "--methods", "fake",
            "--tasks", TASK, "--trials", str(trials), "--no-progress", *extra]


def _rows(db: Path) -> tuple[int, int, list[int]]:
    con = sqlite3.connect(db)
    try:
        n = con.execute("SELECT COUNT(*) FROM trials").fetchone()[0]
        steps = con.execute("SELECT COUNT(*) FROM steps").fetchone()[0]
        seeds = [r[0] for r in con.execute("SELECT seed FROM trials ORDER BY seed")]
    except sqlite3.OperationalError:  # the schema is not there yet
        return 0, 0, []
    finally:
        con.close()
    return n, steps, seeds


def test_a_killed_run_resumes_with_no_duplicate_or_lost_row(tmp_path):
    env, out = _fake_env(tmp_path), tmp_path / "bench"
    db = out / STORE_NAME
    p = subprocess.Popen(_bench(out, env, 4), cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and p.poll() is None and (not db.exists() or _rows(db)[0] < 1):
        time.sleep(0.2)
    assert p.poll() is None, p.stdout.read().decode()[-3000:]
    os.kill(p.pid, signal.SIGKILL)  # after the first trial row, before the last
    p.wait()
    n, steps, seeds = _rows(db)
    assert 1 <= n < 4 and steps == 5 * n and seeds == list(range(10_000, 10_000 + n))
    r = subprocess.run(_bench(out, env, 4), cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"resuming, {n} stored, {4 - n} to run" in r.stdout
    assert _rows(db) == (4, 20, list(range(10_000, 10_004)))
    # a finished cell is read back, not re-run; the tables hold its figures
    r = subprocess.run(_bench(out, env, 4), cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "4 trials read back from the store" in r.stdout, r.stderr[-3000:]
    assert _rows(db) == (4, 20, list(range(10_000, 10_004)))
    con = sqlite3.connect(db)
    causes = dict(con.execute("SELECT s.name, s.failure_cause FROM steps s JOIN trials t ON s.trial_id = t.id "
                              "WHERE t.seed = 10000 ORDER BY s.idx").fetchall())
    revs = {r[0] for r in con.execute("SELECT git_rev FROM trials")}
    assert con.execute("SELECT COUNT(*) FROM runs").fetchone()[0] == 3
    con.close()
    assert causes["open_drawer"] == "timeout" and causes["grasp_banana"] == "grasp_missed"
    assert all(r for r in revs)
    f5 = [r for r in csv.DictReader(open(out / "fig5.csv")) if r["step"] == "grasp_handle"]
    assert f5[0]["trials"] == "4"


@pytest.mark.slow
def test_workers_give_the_rows_of_one_process(tmp_path):
    env = {**_fake_env(tmp_path), "FAKE_METHOD_DELAY": "0"}
    rows = {}
    for workers in (1, 2):
        out = tmp_path / f"bench{workers}"
        r = subprocess.run(_bench(out, env, 3, "--workers", str(workers)), cwd=ROOT, env=env, capture_output=True,
                           text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        con = sqlite3.connect(out / STORE_NAME)
        rows[workers] = con.execute("SELECT t.seed, t.success, t.failure_cause, s.idx, s.success, s.keypoint_error_m, "
                                    "s.failure_cause FROM trials t JOIN steps s ON s.trial_id = t.id "
                                    "ORDER BY t.seed, s.idx").fetchall()
        con.close()
    assert len(rows[1]) == 15 and rows[1] == rows[2]


def test_the_command_names_the_flag_at_fault(tmp_path, capsys):
    from roboseek_ms.cli import main

    for args, says in ((["--variants", "no-te"], "--attention-no-te"), (["--trials", "0"], "--trials")):
        with pytest.raises(SystemExit) as e:  # refused while the flags are parsed
            main(["benchmark", "--out", str(tmp_path), *args])
        assert e.value.code == 2
        assert says in " ".join(capsys.readouterr().err.split())
    assert main(["benchmark", "--out", str(tmp_path / "none"), "--tables-only"]) == 2
    assert "no benchmark store" in capsys.readouterr().err


def _task_attention(path, env, robot):
    import json

    path.write_text(json.dumps({"format": "roboseek-attention/2", "env": env, "robot": robot, "steps": {}}))
    return path


def test_one_attention_file_per_task_goes_to_that_tasks_cells_alone(tmp_path):
    """Table 1 needs roboseek on every task, and each task has its own pipeline run: each file's
    ``env`` and ``robot`` say whose cells it is for; a task with none runs no roboseek cell and a
    line says so; two files for one task and robot, or an env-less file beside others, are refused."""
    oven = "RoboSeek-OvenPlacing-v1"
    pick = "RoboSeek-DrawerPickOut-v1"
    a = _task_attention(tmp_path / "drawer.json", TASK, "kinova_gen3")
    b = _task_attention(tmp_path / "oven.json", oven, "kinova_gen3")
    lines = []
    cfg = BenchmarkCmd(out=tmp_path, tasks=(TASK, oven, pick), methods=("roboseek",), attention=(a, b), trials=2)
    cells = {c.key.task: c for c in plan(cfg, log=lines.append)}
    assert sorted(cells) == sorted([TASK, oven])
    assert cells[TASK].cmd.attention == a and cells[oven].cmd.attention == b
    assert cells[TASK].config["attention_sha256"] != cells[oven].config["attention_sha256"]
    assert any(pick in x and "skipped" in x and "--attention" in x for x in lines), lines
    with pytest.raises(ValueError, match="both for"):
        BenchmarkCmd(out=tmp_path, attention=(a, _task_attention(tmp_path / "again.json", TASK, "kinova_gen3")))
    legacy = _attention(tmp_path / "legacy.json", actuators=False)
    with pytest.raises(ValueError, match="only one"):
        BenchmarkCmd(out=tmp_path, attention=(a, legacy))
    with pytest.raises(ValueError, match="unknown|not a registered|RoboSeek-Nope-v1"):
        BenchmarkCmd(out=tmp_path, attention=(_task_attention(tmp_path / "bad.json", "RoboSeek-Nope-v1", "piper"),))
    one = BenchmarkCmd(out=tmp_path, tasks=(TASK, oven), methods=("roboseek",), attention=legacy, trials=2)
    assert [c.cmd.attention for c in plan(one, log=lambda *_: None)] == [legacy, legacy]  # for every task
