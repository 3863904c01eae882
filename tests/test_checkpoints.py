"""Checkpoints are read weights-only, and their file, robot and network are checked before use."""

import shutil

import numpy as np
import pytest
import torch

from roboseek_ms.cli import main
from roboseek_ms.policy.checkpoint import PACKAGED_DIR, load_actuator, read_checkpoint
from roboseek_ms.rl.runner import numpy_rng_state, set_numpy_rng_state

PIPER = PACKAGED_DIR / "actuator_piper.pt"


class _WritesAFile:
    """Unpickling this object writes ``target``: what a crafted checkpoint could do."""

    def __init__(self, target):
        self.target = str(target)

    def __reduce__(self):
        return (exec, (f"open({self.target!r}, 'w').write('ran')",))


@pytest.fixture
def crafted(tmp_path):
    target = tmp_path / "written_by_unpickling.txt"
    state = torch.load(PIPER, weights_only=True)
    state["payload"] = _WritesAFile(target)
    path = tmp_path / "crafted.pt"
    torch.save(state, path)
    return path, target


def test_a_crafted_checkpoint_is_refused_and_runs_nothing(crafted, tmp_path, capsys):
    path, target = crafted
    with pytest.raises(ValueError, match="refused"):
        load_actuator(path)
    assert not target.exists()
    assert main(["eval-actuator", "--robot", "piper", "--checkpoint", str(path), "--backend", "twin",
                 "--episodes", "1", "--no-progress"]) == 2
    assert main(["train", "--robot", "piper", "--finetune-from", str(path), "--out", str(tmp_path / "run"),
                 "--total-steps", "8", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("refused") == 2 and str(path) in err
    assert not target.exists()


def _corrupt(tmp_path):
    path = tmp_path / "corrupt.pt"
    path.write_bytes(PIPER.read_bytes()[:5000])
    return path


def _resume_dir(tmp_path, source):
    out = tmp_path / "resume"
    out.mkdir()
    shutil.copy(source, out / "checkpoint.pt")
    return out


@pytest.mark.parametrize("fault", ["wrong_robot", "corrupt"])
@pytest.mark.parametrize("how", ["finetune", "resume", "eval"])
def test_wrong_robot_and_corrupt_checkpoints_get_a_clear_error(tmp_path, capsys, fault, how):
    source = PIPER if fault == "wrong_robot" else _corrupt(tmp_path)
    robot = "kinova_gen3" if fault == "wrong_robot" else "piper"
    if how == "finetune":
        args = ["train", "--robot", robot, "--finetune-from", str(source), "--out", str(tmp_path / "run")]
    elif how == "resume":
        out = _resume_dir(tmp_path, source)
        source = out / "checkpoint.pt"
        args = ["train", "--robot", robot, "--resume", "--out", str(out)]
    else:
        args = ["eval-actuator", "--robot", robot, "--checkpoint", str(source), "--backend", "twin"]
    assert main(args + ["--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"checkpoint {source}" in err, err
    if fault == "wrong_robot":
        assert "field 'robot' is 'piper'" in err and "'kinova_gen3'" in err, err
    else:
        assert "cannot be read as a torch checkpoint" in err, err
    assert not (tmp_path / "run").exists()


def test_another_network_shape_is_named_before_training(tmp_path, capsys):
    assert main(["train", "--robot", "piper", "--finetune-from", str(PIPER), "--arch", "mlp",
                 "--out", str(tmp_path / "run"), "--no-progress"]) == 2
    assert "field 'actuator_config.arch' is 'transformer', this run's is 'mlp'" in capsys.readouterr().err


def test_packaged_checkpoints_load_weights_only():
    for path in sorted(PACKAGED_DIR.glob("actuator_*.pt")):
        state = torch.load(path, weights_only=True)
        policy, meta = load_actuator(path, robot=state["robot"])
        for k, v in policy.state_dict().items():
            assert torch.equal(v, state["policy"][k]), k
        assert meta["robot"] == path.stem.removeprefix("actuator_")


def test_numpy_rng_state_round_trips_and_older_checkpoints_still_read(tmp_path):
    np.random.seed(3)
    saved = numpy_rng_state()
    expected = np.random.rand(4)
    set_numpy_rng_state(saved)
    assert np.array_equal(np.random.rand(4), expected)
    # a checkpoint of the older kind: NumPy's tuple, one uint32 ndarray inside
    np.random.seed(3)
    state = torch.load(PIPER, weights_only=True)
    state["numpy_rng"] = np.random.get_state()
    torch.save(state, tmp_path / "old.pt")
    set_numpy_rng_state(read_checkpoint(tmp_path / "old.pt")["numpy_rng"])
    assert np.array_equal(np.random.rand(4), expected)


def test_the_reacher_reads_the_actuators_training_space_from_its_checkpoint(tmp_path):
    from roboseek_ms.execute.reachers import load_reacher, training_spaces
    from roboseek_ms.execute.robot import RobotFacts
    from roboseek_ms.policy.checkpoint import packaged_checkpoint, read_checkpoint
    from roboseek_ms.tasks.reach import DEFAULT_ATTENTION_SPACES

    default = DEFAULT_ATTENTION_SPACES["kinova_gen3"]
    state = read_checkpoint(packaged_checkpoint("kinova_gen3"))
    # the packaged actuator's metadata names no space: the robot's default
    assert training_spaces(state, "kinova_gen3") == [default]
    # a training run's config moves the centre and extents
    moved = training_spaces({"train": {"attention_center": [0.5, 0.1, 0.2], "attention_half_extents": None}},
                            "kinova_gen3")[0]
    assert moved.center_pos == (0.5, 0.1, 0.2) and moved.half_extents == default.half_extents
    # a checkpoint that names its spaces: those, through load_reacher
    side = {"center_pos": [0.55, 0.0, 0.1], "half_extents": [0.05, 0.05, 0.05], "cone_half_angle": 0.3}
    state["attention_spaces"] = [side]
    path = tmp_path / "side.pt"
    torch.save(state, path)
    facts = RobotFacts("kinova_gen3", 7, torch.ones(7), torch.zeros(7), torch.zeros(3), torch.tensor([1.0, 0, 0, 0]),
                       0.0, 0.8, 0.0, 20)
    reacher = load_reacher(facts, "auto", path)
    spaces = reacher.actuator.spaces
    assert len(spaces) == 1 and spaces[0].center_pos == (0.55, 0.0, 0.1) and spaces[0].cone_half_angle == 0.3
    inside = torch.tensor([[0.55, 0.0, 0.12]])
    outside = torch.tensor([[0.40, 0.0, 0.12]])
    down = torch.tensor([[0.0, 1.0, 0.0, 0.0]])
    assert bool(reacher.actuator.covers(inside, down)[0]) and not bool(reacher.actuator.covers(outside, down)[0])
    state["attention_spaces"] = [{"center_pos": [0.5, 0.0]}]
    torch.save(state, path)
    with pytest.raises(ValueError, match=r"side.pt.*attention_spaces"):
        load_reacher(facts, "auto", path)
