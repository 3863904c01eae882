"""Atomic writes: killed runs' temporaries are cleaned by the next write, files follow the umask,
existing folders are replaced only when asked."""

import os
import stat
import subprocess
import sys
import time

import pytest

from roboseek_ms.utils.io import atomic_dir, save_atomic

KILLED_MID_WRITE = """
import os, signal, sys
from roboseek_ms.utils.io import atomic_dir, save_atomic
target = sys.argv[2]
def die(tmp):
    open(tmp, "w").write("half")
    os.kill(os.getpid(), signal.SIGKILL)
if sys.argv[1] == "file":
    save_atomic(die, target)
else:
    with atomic_dir(target, overwrite=True) as tmp:
        die(os.path.join(tmp, "half.txt"))
"""


def _kill_mid_write(kind: str, target) -> None:
    r = subprocess.run([sys.executable, "-c", KILLED_MID_WRITE, kind, str(target)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == -9, (r.returncode, r.stderr[-2000:])


def _siblings(target):
    return sorted(p.name for p in target.parent.iterdir() if p.name != target.name)


@pytest.mark.parametrize("kind", ["file", "folder"])
def test_a_killed_writes_temporaries_are_cleaned_by_the_next(tmp_path, kind):
    target = tmp_path / ("checkpoint.pt" if kind == "file" else "object_1")
    _kill_mid_write(kind, target)
    left = _siblings(target)
    assert len(left) == 1 and left[0].startswith(f".{target.name}"), left  # what kill -9 leaves
    assert not target.exists()
    if kind == "file":
        save_atomic({"x": 1}, target)
    else:
        with atomic_dir(target) as tmp:
            (tmp / "asset.json").write_text("{}")
    assert target.exists() and _siblings(target) == [], _siblings(target)


def test_a_live_writers_temporary_is_left_alone(tmp_path):
    target = tmp_path / "report.json"
    live = tmp_path / f".report.json.tmp-{os.getpid()}-abc.json"  # this process: still writing
    live.write_text("")
    save_atomic({"x": 1}, target)
    assert live.exists()


@pytest.mark.parametrize("umask,file_mode,dir_mode", [(0o022, 0o644, 0o755), (0o002, 0o664, 0o775),
                                                      (0o077, 0o600, 0o700)])
def test_written_files_and_folders_follow_the_umask(tmp_path, umask, file_mode, dir_mode):
    old = os.umask(umask)
    try:
        save_atomic({"x": 1}, tmp_path / "r.json")
        save_atomic({"x": 1}, tmp_path / "c.pt")
        with atomic_dir(tmp_path / "pkg") as tmp:
            (tmp / "asset.json").write_text("{}")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "r.json").stat().st_mode) == file_mode
    assert stat.S_IMODE((tmp_path / "c.pt").stat().st_mode) == file_mode
    assert stat.S_IMODE((tmp_path / "pkg").stat().st_mode) == dir_mode


def test_an_existing_folder_is_replaced_only_when_asked(tmp_path):
    out = tmp_path / "capture"
    out.mkdir()
    (out / "cameras.json").write_text("mine")
    with pytest.raises(FileExistsError, match="pass --overwrite"):
        with atomic_dir(out):
            raise AssertionError("never reached")
    assert (out / "cameras.json").read_text() == "mine"
    with atomic_dir(out, overwrite=True) as tmp:
        (tmp / "cameras.json").write_text("new")
    assert (out / "cameras.json").read_text() == "new" and _siblings(out) == []


def test_a_report_path_that_is_a_folder_is_refused(tmp_path):
    with pytest.raises(IsADirectoryError, match="is a folder"):
        save_atomic({"x": 1}, tmp_path)


@pytest.mark.parametrize("command", [
    ["eval-actuator", "--robot", "piper", "--backend", "twin", "--episodes", "1", "--no-progress"],
    ["reconstruct", "no-such-capture"],
    ["cem", "--step", "grasp_handle", "--world", "library", "--no-progress"],
    ["demo", "--episodes", "1"],
])
@pytest.mark.parametrize("bad", ["txt", "folder", "under_a_file"])
def test_a_bad_report_path_is_refused_before_the_run(tmp_path, capsys, command, bad):
    from roboseek_ms.cli import main

    (tmp_path / "afile").write_text("")
    (tmp_path / "runs.json").mkdir()  # a folder that happens to end in .json
    report = {"txt": tmp_path / "rep.txt", "folder": tmp_path / "runs.json",
              "under_a_file": tmp_path / "afile" / "rep.json"}[bad]
    t = time.time()
    with pytest.raises(SystemExit) as e:
        main(command + ["--report", str(report)])
    assert e.value.code == 2 and time.time() - t < 10, "refused only after the run"
    err = capsys.readouterr().err
    why = {"txt": "must name a .json file", "folder": "is a folder", "under_a_file": "is a file, so its folder"}[bad]
    assert why in " ".join(err.split()), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "runs.json"]
    assert not list((tmp_path / "runs.json").iterdir())


def test_a_report_folder_that_can_be_created_passes(tmp_path):
    from roboseek_ms.utils.io import check_output_path

    check_output_path(tmp_path / "new" / "deeper" / "rep.json")
    assert not (tmp_path / "new").exists()  # checked, not created
