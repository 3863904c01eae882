"""``roboseek benchmark --ray ADDRESS``: trials as Ray tasks give the rows of the local run; without
Ray installed the flag is refused with the extra to install."""

import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from roboseek_ms.eval.benchmark import BenchmarkCmd
from roboseek_ms.eval.store import STORE_NAME

ROOT = Path(__file__).resolve().parents[1]
TASK = "RoboSeek-DrawerPlacing-v1"


def test_ray_flag_without_ray_installed_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ValueError, match=r"--ray: Ray is not installed.*roboseek-ms\[ray\]"):
        BenchmarkCmd(out=tmp_path, ray="local")
    with pytest.raises(ValueError, match="--ray: give the Ray cluster's address"):
        BenchmarkCmd(out=tmp_path, ray=" ")


def _fake_env(tmp_path: Path) -> dict:
    """A real entry point for tests/fake_method.py (a dist-info on the path, which Ray's workers
    inherit with the environment)."""
    dist = tmp_path / "site" / "roboseek_fake_method-0.0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: roboseek-fake-method\nVersion: 0.0\n")
    (dist / "entry_points.txt").write_text("[roboseek_ms.methods]\nfake = fake_method:FakeMethod\n")
    path = os.pathsep.join([str(ROOT), str(ROOT / "tests"), str(tmp_path / "site")])
    return {**os.environ, "PYTHONPATH": path, "FAKE_METHOD_DELAY": "0"}


def _rows(db: Path) -> list[tuple]:
    con = sqlite3.connect(db)
    try:
        return con.execute("SELECT t.task, t.method, t.world, t.seed, t.config_hash, t.success, t.failure_cause, "
                           "t.control_steps, s.idx, s.name, s.success, s.keypoint_error_m, s.held, s.failure_cause "
                           "FROM trials t JOIN steps s ON s.trial_id = t.id ORDER BY t.seed, s.idx").fetchall()
    finally:
        con.close()


@pytest.mark.slow
def test_ray_tasks_give_the_rows_of_the_local_run(tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (the optional extra: pip install 'roboseek-ms[ray]')")
    env = _fake_env(tmp_path)
    rows = {}
    for name, extra in (("local", []), ("ray", ["--ray", "local"])):
        out = tmp_path / name
        cmd = [sys.executable, "-m", "roboseek_ms.cli", "benchmark", "--out", str(out), "--methods", "fake",
               "--tasks", TASK, "--trials", "3", "--no-progress", *extra]
        r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
        assert ("3 trials as Ray tasks on local" in r.stdout) == (name == "ray"), r.stdout[-2000:]
        rows[name] = _rows(out / STORE_NAME)
    assert len(rows["local"]) == 15  # 3 trials x 5 steps
    assert rows["ray"] == rows["local"]
