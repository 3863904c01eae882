"""The attention-space optimizer (CEM, RoboSeek Algorithm 1): convergence, batching, stop rules,
config errors, pose parameterisation, and atomic history/plot outputs."""

from __future__ import annotations

import json
import math

import pytest
import torch

from roboseek_ms.cem import CEMConfig, CEMResult, cross_entropy_method, load_history, plot_history, save_history
from roboseek_ms.cem import history as cem_history
from roboseek_ms.keypoints.attention import GaussianSpace
from roboseek_ms.keypoints.pose import pose_to_pose_vector, pose_vector_to_pose
from roboseek_ms.utils.geometry import quat_angle, quat_mul

X_STAR = torch.tensor([0.5, 0.1, 0.3], dtype=torch.float64)
NEVER = 1e-12
"""An eps below the min_std floor: the run goes to T (and says so with a warning)."""
never_eps = pytest.mark.filterwarnings("ignore:CEM. min_std")


class CountingEvaluator:
    """Wraps an evaluator, recording the shape of every batch it gets."""

    def __init__(self, fn):
        self.fn, self.shapes = fn, []

    def __call__(self, batch: torch.Tensor) -> torch.Tensor:
        self.shapes.append(tuple(batch.shape))
        return self.fn(batch)


def quadratic(batch: torch.Tensor) -> torch.Tensor:
    return -((batch.double() - X_STAR) ** 2).sum(-1)


# ------------------------------------------------------------------------- the quadratic
def test_quadratic_converges_from_far_prior_and_stops_on_eps():
    """0.3 m off with std 0.05 (6 std): the paper's update alone stalls (see the next test); with the
    decaying extra noise the mean reaches x* and Sigma shrinks below eps."""
    space0 = GaussianSpace.diagonal(X_STAR + torch.tensor([0.3, 0.0, 0.0], dtype=torch.float64), 0.05)
    cfg = CEMConfig(m=16, n=1, k=4, max_iters=40, eps=1e-5, noise_std=0.05, noise_decay=0.8, seed=0)
    ev = CountingEvaluator(quadratic)
    res = cross_entropy_method(ev, space0, cfg, progress=False)

    assert res.stopped_by == "eps"
    assert res.iterations < cfg.max_iters
    assert (res.space.mean - X_STAR).norm().item() < 5e-3
    norms = [space0.cov_norm()] + [r["cov_norm"] for r in res.history]
    assert norms[-1] < cfg.eps and norms[-1] < 1e-2 * norms[0]
    # monotonic-ish: every later third of the run sits below the one before it
    third = len(norms) // 3
    assert max(norms[2 * third:]) < min(norms[:third])
    assert ev.shapes == [(cfg.m * cfg.n, 3)] * res.iterations
    assert res.best_return > quadratic(space0.mean[None]).item()
    assert res.best_return == max(r["best_return"] for r in res.history)


def test_quadratic_paper_update_stalls_when_prior_is_far():
    """The documented limit: the paper's update travels ~2-3 prior stds, then Sigma collapses."""
    space0 = GaussianSpace.diagonal(X_STAR + torch.tensor([0.3, 0.0, 0.0], dtype=torch.float64), 0.05)
    res = cross_entropy_method(quadratic, space0, CEMConfig(m=16, n=1, k=4, max_iters=30), progress=False)
    err = (res.space.mean - X_STAR).norm().item()
    assert 0.05 < err < 0.3  # moved toward x*, but stalled far from it
    assert res.stopped_by == "eps"


def test_quadratic_prior_covering_the_error_converges_with_paper_update():
    """Prior 3 cm off with std 3 cm, the paper's algorithm (no extra noise). 16 of 64 elites: with
    the default 4 of 16, Sigma collapses within a few iterations and the mean can stall ~1-2 cm off."""
    space0 = GaussianSpace.diagonal(X_STAR + torch.tensor([0.0, 0.03, 0.0], dtype=torch.float64), 0.03)
    res = cross_entropy_method(quadratic, space0, CEMConfig(m=64, n=1, k=16, max_iters=20, eps=1e-7), progress=False)
    assert res.stopped_by == "eps"
    assert (res.space.mean - X_STAR).norm().item() < 5e-3


def test_stop_after_T_with_tiny_eps():
    space0 = GaussianSpace.diagonal(X_STAR + 0.01, 0.02)
    cfg = CEMConfig(m=8, n=2, k=3, max_iters=5, eps=NEVER, min_std=1e-4)
    ev = CountingEvaluator(quadratic)
    with pytest.warns(UserWarning, match="eps stop can never fire"):
        res = cross_entropy_method(ev, space0, cfg, progress=False)
    assert res.stopped_by == "max_iters"
    assert res.iterations == cfg.max_iters == len(res.history)
    assert res.rollouts == cfg.max_iters * cfg.m * cfg.n
    assert ev.shapes == [(cfg.m * cfg.n, 3)] * cfg.max_iters


# ------------------------------------------------------------------------ a batched toy env
class ToyReachEnv:
    """A batched point 'robot': each of ``num_envs`` rollouts drives a point toward its commanded
    keypoint for a few steps with Gaussian noise; the task reward is -distance of the final point to a
    hidden target (it peaks when the keypoint is the target)."""

    def __init__(self, num_envs: int, target, steps: int = 10, gain: float = 0.6, noise: float = 0.002, seed: int = 1):
        self.num_envs, self.steps, self.gain, self.noise = num_envs, steps, gain, noise
        self.target = torch.as_tensor(target, dtype=torch.float32)
        self.gen = torch.Generator().manual_seed(seed)
        self.batches = 0

    def reset(self) -> torch.Tensor:
        self.point = torch.zeros(self.num_envs, 3) + 0.005 * torch.randn(self.num_envs, 3, generator=self.gen)
        return self.point

    def step(self, keypoints: torch.Tensor) -> torch.Tensor:
        self.point = self.point + self.gain * (keypoints - self.point)
        self.point = self.point + self.noise * torch.randn(self.num_envs, 3, generator=self.gen)
        return self.point

    def rollout(self, keypoints: torch.Tensor) -> torch.Tensor:
        assert keypoints.shape == (self.num_envs, 3), keypoints.shape
        self.batches += 1
        self.reset()
        for _ in range(self.steps):
            self.step(keypoints)
        return -(self.point - self.target).norm(dim=-1)


@pytest.mark.parametrize(
    "cfg",
    [
        CEMConfig(m=64, n=2, k=16, max_iters=8, seed=3),  # the paper's update
        CEMConfig(m=16, n=4, k=4, max_iters=8, seed=3, noise_std=0.01),  # default sizes, decaying extra noise
    ],
    ids=["paper-64x2-k16", "default-16x4-k4-noise"],
)
def test_batched_toy_reach_env(cfg):
    target = X_STAR.float()
    env = ToyReachEnv(cfg.m * cfg.n, target)
    ev = CountingEvaluator(env.rollout)
    space0 = GaussianSpace.diagonal(X_STAR + torch.tensor([0.03, 0.0, 0.0], dtype=torch.float64), 0.03)
    res = cross_entropy_method(ev, space0, cfg, progress=False)

    # one batched call of all m*n rollouts per iteration
    assert env.batches == res.iterations == len(ev.shapes)
    assert ev.shapes == [(cfg.m * cfg.n, 3)] * res.iterations
    assert res.rollouts == res.iterations * cfg.m * cfg.n
    # the mean comes within 1 cm of the hidden target, and the return is lifted
    assert (res.space.mean - X_STAR).norm().item() < 0.01
    assert res.history[-1]["mean_return"] > res.history[0]["mean_return"] + 0.01

    def mean_return(kp):
        return env.rollout(torch.as_tensor(kp, dtype=torch.float32).expand(env.num_envs, 3)).mean().item()

    assert mean_return(res.space.mean) > mean_return(space0.mean) + 0.015


# ------------------------------------------------------------------------------- contracts
@never_eps
def test_evaluate_once_per_iteration_and_row_layout():
    """Candidate i's n rollouts are consecutive rows; per-candidate returns are their mean."""
    cfg = CEMConfig(m=5, n=3, k=2, max_iters=3, eps=NEVER)
    seen = []

    def evaluate(batch):
        seen.append(batch.clone())
        noise = torch.arange(batch.shape[0], dtype=torch.float64) % cfg.n - 1.0  # -1, 0, 1 per candidate
        return quadratic(batch) + noise

    res = cross_entropy_method(evaluate, GaussianSpace.diagonal([0.0, 0.0, 0.0], 0.1), cfg, progress=False)
    assert len(seen) == res.iterations == 3
    for batch, rec in zip(seen, res.history):
        assert batch.shape == (cfg.m * cfg.n, 3) and batch.dtype == torch.float32
        per = batch.reshape(cfg.m, cfg.n, 3)
        assert torch.equal(per, per[:, :1].expand_as(per))
        cands = torch.tensor(rec["candidates"], dtype=torch.float64)
        assert torch.allclose(per[:, 0].double(), cands, atol=1e-6)
        assert torch.allclose(torch.tensor(rec["returns"], dtype=torch.float64), quadratic(per[:, 0]), atol=1e-12)
        order = torch.tensor(rec["returns"]).argsort(descending=True)[: cfg.k]
        assert rec["elite_indices"] == order.tolist()
        elites = cands[rec["elite_indices"]]
        assert torch.allclose(torch.tensor(rec["new_mean"], dtype=torch.float64), elites.mean(0))
        dev = elites - elites.mean(0)
        mle = dev.T @ dev / cfg.k + cfg.min_std**2 * torch.eye(3, dtype=torch.float64)
        assert torch.allclose(torch.tensor(rec["new_cov"], dtype=torch.float64), mle, atol=1e-12)
    assert res.rollouts == 3 * cfg.m * cfg.n


@never_eps
def test_kept_elites_compete_with_the_next_iteration_and_are_not_rolled_out_again():
    """With keep_elites=1 the best candidate of iteration 1 (here the only good one: returns fall
    after the first call) is an elite of iteration 2 with its stored return; without, it is lost."""
    calls = []

    def evaluate(batch):
        calls.append(batch.clone())
        r = quadratic(batch)
        return r if len(calls) == 1 else r - 100.0  # later candidates are all worse

    space0 = GaussianSpace.diagonal([0.1, 0.0, 0.0], 0.05)
    kept = cross_entropy_method(evaluate, space0, CEMConfig(m=6, n=2, k=2, max_iters=2, eps=NEVER, keep_elites=1),
                                progress=False)
    first, second = kept.history
    best1 = torch.tensor(first["candidates"][first["elite_indices"][0]], dtype=torch.float64)
    assert first["carried"] == [] and len(second["carried"]) == 1
    assert torch.allclose(torch.tensor(second["carried"][0], dtype=torch.float64), best1)
    assert second["carried_returns"] == [pytest.approx(max(first["returns"]))]
    assert second["elite_indices"][0] == 6, "the carried elite (index m) ranks first"
    assert all(b.shape[0] == 12 for b in calls), "kept elites are not rolled out again"
    elites = torch.cat([torch.tensor(second["candidates"], dtype=torch.float64),
                        torch.tensor(second["carried"], dtype=torch.float64)])[second["elite_indices"]]
    assert torch.allclose(torch.tensor(second["new_mean"], dtype=torch.float64), elites.mean(0))
    calls.clear()
    plain = cross_entropy_method(evaluate, space0, CEMConfig(m=6, n=2, k=2, max_iters=2, eps=NEVER), progress=False)
    assert max(plain.history[1]["elite_indices"]) < 6 and plain.history[1]["carried"] == []


def test_kept_elites_and_extra_noise_reach_a_far_prior_more_often():
    """The budget model of a grasp step (bench/cem_budget.py): 72 rollouts from a 3 cm prior.
    The command's defaults (noise 0.02 m decaying by 0.7, one kept elite) end within 1 cm more
    often than noise 0.01/0.8 without elitism."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("cem_budget", Path(__file__).parents[1] / "bench" / "cem_budget.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    old = mod.run(12, 3, 6, 0.01, 0.8, trials=120)
    new = mod.run(12, 3, 6, 0.02, 0.7, trials=120, keep=1)
    assert (new < 0.01).mean() > (old < 0.01).mean() + 0.04, ((new < 0.01).mean(), (old < 0.01).mean())


def test_evaluate_wrong_shape_and_nan_are_errors():
    space0 = GaussianSpace.diagonal([0.0, 0.0, 0.0], 0.1)
    cfg = CEMConfig(m=4, n=2, k=2)
    with pytest.raises(ValueError, match=r"evaluate must return \[m\*n\] = \[8\].*got shape \[4\]"):
        cross_entropy_method(lambda b: torch.zeros(4), space0, cfg, progress=False)
    with pytest.raises(ValueError, match="non-finite"):
        cross_entropy_method(lambda b: torch.full((8,), float("nan")), space0, cfg, progress=False)


@never_eps
def test_callback_sees_each_iteration_and_can_stop():
    calls = []

    def cb(record, space):
        calls.append((record["iteration"], space.dim))
        return record["iteration"] == 2

    res = cross_entropy_method(quadratic, GaussianSpace.diagonal([0.0, 0.0, 0.0], 0.1),
                               CEMConfig(max_iters=6, eps=NEVER), progress=False, callback=cb)
    assert calls == [(1, 3), (2, 3)]
    assert res.stopped_by == "callback" and res.iterations == 2


def test_seed_makes_runs_reproducible():
    space0 = GaussianSpace.diagonal([0.1, 0.2, 0.3], 0.05)
    a = cross_entropy_method(quadratic, space0, CEMConfig(seed=7), progress=False)
    b = cross_entropy_method(quadratic, space0, CEMConfig(seed=7), progress=False)
    c = cross_entropy_method(quadratic, space0, CEMConfig(seed=8), progress=False)
    assert torch.equal(a.space.mean, b.space.mean)
    assert not torch.equal(a.space.mean, c.space.mean)


# ------------------------------------------------------------------------------ config errors
@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(m=4, k=5), "k=5 elites > m=4 candidates"),
        (dict(n=0), "n=0"),
        (dict(m=0), "m=0"),
        (dict(k=-1), "k=-1"),
        (dict(max_iters=0), "max_iters=0"),
        (dict(eps=0.0), "eps=0.0"),
        (dict(min_std=-1e-3), "min_std=-0.001"),
        (dict(noise_std=-0.1), "noise_std=-0.1"),
        (dict(noise_decay=1.5), "noise_decay=1.5"),
        (dict(k=2, keep_elites=3), "keep_elites=3 must be in"),
        (dict(keep_elites=-1), "keep_elites=-1"),
    ],
)
def test_config_errors_name_field_and_value(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("*", r"\*")):
        CEMConfig(**kwargs)


def test_config_rejects_non_integers():
    with pytest.raises(TypeError, match="m=2.5"):
        CEMConfig(m=2.5)


def test_gaussian_space_validation():
    with pytest.raises(ValueError, match="positive-definite.*smallest eigenvalue is -1"):
        GaussianSpace([0.0, 0.0], [[1.0, 0.0], [0.0, -1.0]])
    with pytest.raises(ValueError, match="positive-definite"):
        GaussianSpace([0.0, 0.0], [[1.0, 1.0], [1.0, 1.0]])  # singular
    with pytest.raises(ValueError, match="symmetric"):
        GaussianSpace([0.0, 0.0], [[1.0, 0.5], [0.0, 1.0]])
    with pytest.raises(ValueError, match=r"cov must be \[D, D\] = \[3, 3\].*got shape \[2, 2\]"):
        GaussianSpace([0.0, 0.0, 0.0], torch.eye(2))
    with pytest.raises(ValueError, match="finite"):
        GaussianSpace([0.0, float("nan")], torch.eye(2))
    with pytest.raises(ValueError, match="std must be > 0"):
        GaussianSpace.diagonal([0.0, 0.0], [0.1, 0.0])


def test_gaussian_space_sample_and_dict_roundtrip():
    cov = torch.tensor([[4e-4, 1e-4, 0.0], [1e-4, 2e-4, 0.0], [0.0, 0.0, 1e-4]], dtype=torch.float64)
    space = GaussianSpace([0.4, -0.1, 0.2], cov)
    x = space.sample(20000, torch.Generator().manual_seed(0))
    assert x.shape == (20000, 3) and x.dtype == torch.float64
    assert torch.allclose(x.mean(0), space.mean, atol=1e-3)
    assert torch.allclose(torch.cov(x.T), cov, atol=2e-5)
    back = GaussianSpace.from_dict(json.loads(json.dumps(space.to_dict())))
    assert torch.equal(back.mean, space.mean) and torch.equal(back.cov, space.cov)
    assert space.cov_norm() == pytest.approx(torch.linalg.matrix_norm(cov).item())


# ----------------------------------------------------------------------- pose parameterisation
def test_pose_vector_positions_only_keeps_reference_orientation():
    vec = torch.tensor([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])
    pos, quat = pose_vector_to_pose(vec, (0.0, 1.0, 0.0, 0.0))
    assert torch.equal(pos, vec)
    assert torch.allclose(quat, torch.tensor([[0.0, 1.0, 0.0, 0.0]] * 2))
    assert torch.equal(pose_to_pose_vector(pos), vec)


def test_pose_vector_rotation_roundtrip_and_convention():
    g = torch.Generator().manual_seed(0)
    n = 64
    ref = torch.randn(n, 4, generator=g, dtype=torch.float64)
    ref = ref / ref.norm(dim=-1, keepdim=True)
    axis = torch.randn(n, 3, generator=g, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = torch.rand(n, generator=g, dtype=torch.float64) * 3.0
    angle[:4] = torch.tensor([0.0, 1e-10, 1e-6, 1e-3], dtype=torch.float64)  # tiny angles stay exact
    vec = torch.cat([torch.randn(n, 3, generator=g, dtype=torch.float64), axis * angle[:, None]], -1)
    pos, quat = pose_vector_to_pose(vec, ref)
    assert pos.shape == (n, 3) and quat.shape == (n, 4)
    assert torch.allclose(quat.norm(dim=-1), torch.ones(n, dtype=torch.float64))
    # the rotation vector's angle is the angle between the pose and the reference
    assert torch.allclose(quat_angle(quat, ref), angle, atol=1e-6)
    back = pose_to_pose_vector(pos, quat, ref)
    assert torch.allclose(back, vec, atol=1e-9)
    # relative in the reference's frame: q = ref * exp(r). The reference (0, 1, 0, 0) flips x, so its
    # local z points down the world's -z: +90 deg about the local z is -90 deg about the world's z.
    ref0 = torch.tensor([0.0, 1.0, 0.0, 0.0])
    _, q = pose_vector_to_pose(torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, math.pi / 2]), ref0)
    h = math.sqrt(0.5)
    world_minus_z = torch.tensor([h, 0.0, 0.0, -h])
    assert torch.allclose(q[0], quat_mul(world_minus_z, ref0), atol=1e-6)
    assert torch.allclose(q[0], torch.tensor([0.0, h, -h, 0.0]), atol=1e-6)


@never_eps
def test_cem_in_six_d_pose_space():
    """CEM over [x, y, z, rx, ry, rz]: reward peaks at a target pose. k > D keeps the elites'
    covariance full-rank."""
    ref = torch.tensor([0.0, 1.0, 0.0, 0.0])
    tgt_pos = torch.tensor([0.45, 0.05, 0.25])
    tgt_quat = pose_vector_to_pose(torch.tensor([0.0, 0.0, 0.0, 0.1, -0.05, 0.2]), ref)[1]

    def evaluate(batch):
        pos, quat = pose_vector_to_pose(batch, ref)
        return -(pos - tgt_pos).norm(dim=-1) - 0.1 * quat_angle(quat, tgt_quat.expand_as(quat))

    space0 = GaussianSpace.diagonal(torch.tensor([0.47, 0.05, 0.25, 0.0, 0.0, 0.0]), [0.02] * 3 + [0.2] * 3)
    res = cross_entropy_method(evaluate, space0, CEMConfig(m=64, k=16, n=1, max_iters=25, eps=NEVER), progress=False)
    pos, quat = pose_vector_to_pose(res.space.mean, ref)
    assert (pos[0].double() - tgt_pos.double()).norm().item() < 5e-3
    assert quat_angle(quat[0], tgt_quat[0].double()).item() < 0.1


# --------------------------------------------------------------------------------- outputs
def _small_result() -> CEMResult:
    cfg = CEMConfig(m=8, n=2, k=3, max_iters=4, eps=NEVER)
    with pytest.warns(UserWarning):
        return cross_entropy_method(quadratic, GaussianSpace.diagonal(X_STAR + 0.02, 0.02), cfg, progress=False)


def test_history_json_and_png_written(tmp_path):
    res = _small_result()
    js = save_history(res, tmp_path / "out" / "cem.json")
    png = plot_history(res, tmp_path / "out" / "cem.png")
    assert js.exists() and png.exists()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    raw = json.loads(js.read_text())
    assert raw["iterations"] == res.iterations == len(raw["history"]) == 4
    assert raw["cov_norm"] == "frobenius"
    back = load_history(js)
    assert back.iterations == res.iterations and back.rollouts == res.rollouts
    assert back.stopped_by == res.stopped_by and back.config == res.config
    assert torch.equal(back.space.mean, res.space.mean) and torch.equal(back.best, res.best)
    assert back.history == res.history
    # plotting a loaded result works too
    plot_history(back, tmp_path / "again.png")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["cem.json", "cem.png"]


def test_failed_writes_leave_no_partial_files(tmp_path, monkeypatch):
    res = _small_result()

    def broken_write(path, text):
        with open(path, "w") as f:
            f.write(text[: len(text) // 2])
        raise OSError("disk full")

    monkeypatch.setattr(cem_history, "_write_text", broken_write)
    with pytest.raises(OSError, match="disk full"):
        save_history(res, tmp_path / "cem.json")
    assert list(tmp_path.iterdir()) == []

    from matplotlib.figure import Figure

    def broken_savefig(self, fname, *args, **kwargs):
        with open(fname, "wb") as f:
            f.write(b"\x89PNG partial")
        raise RuntimeError("renderer died")

    monkeypatch.setattr(Figure, "savefig", broken_savefig)
    with pytest.raises(RuntimeError, match="renderer died"):
        plot_history(res, tmp_path / "cem.png")
    assert list(tmp_path.iterdir()) == []

    # an earlier good file at the target survives a failed rewrite untouched
    monkeypatch.undo()
    good = save_history(res, tmp_path / "cem.json").read_text()
    monkeypatch.setattr(cem_history, "_write_text", broken_write)
    with pytest.raises(OSError):
        save_history(res, tmp_path / "cem.json")
    assert (tmp_path / "cem.json").read_text() == good
    assert [p.name for p in tmp_path.iterdir()] == ["cem.json"]


def test_progress_bar_shows_best_and_cov(capsys):
    cross_entropy_method(quadratic, GaussianSpace.diagonal(X_STAR, 0.01), CEMConfig(max_iters=2), progress=True)
    err = capsys.readouterr().err
    assert "CEM" in err and "best=" in err and "cov=" in err


def test_rollout_worker_count_is_checked_and_capped(monkeypatch):
    from roboseek_ms.cem import pool
    from roboseek_ms.loop.commands import CemCmd

    with pytest.raises(ValueError, match="--rollout-workers must be >= -1"):
        CemCmd(rollout_workers=-2)
    with pytest.raises(ValueError, match="rollout workers must be >= 0"):
        pool.RolloutPool(pool.EnvSpec("RoboSeek-DrawerPlacing-v1", "kinova_gen3"), workers=-1)
    monkeypatch.setattr(pool.os, "cpu_count", lambda: 16)
    assert pool.auto_workers(-1, 72) == 3, "at most 3 simulators beside this one"
    assert pool.auto_workers(-1, 2) == 1, "no more workers than rollouts to share"
    assert pool.auto_workers(5, 2) == 5, "a count given is kept"
    monkeypatch.setattr(pool.os, "cpu_count", lambda: 1)
    assert pool.auto_workers(-1, 72) == 0, "one core: all in this process"


def test_a_refinement_carries_over_only_where_its_gain_stands_out_of_the_scenes_spread():
    from roboseek_ms.loop.refine_task import carries_over

    base = [1.43, 1.40, 1.45, 1.47, 1.41]
    # the handle grasp's depth: a large gain in every scene
    assert carries_over([0.16, 0.17, 0.15, 0.18, 0.16], [1.46] * 5, 0.01)
    # the banana grasp 7 cm off centre: +0.02 on average, one scene much worse
    assert not carries_over(base, [1.50, 1.47, 1.52, 1.54, 1.25], 0.01)
    # a steady small gain above min_gain carries over; below it, not
    assert carries_over(base, [b + 0.03 for b in base], 0.01)
    assert not carries_over(base, [b + 0.005 for b in base], 0.01)
    assert not carries_over([], [], 0.01)
    # the default asks for a twentieth of a grasp: +0.02 in every scene (the TCP 2 mm nearer the
    # banana's surface, both grasps holding) is not kept
    assert not carries_over(base, [b + 0.02 for b in base])
    assert carries_over(base, [b + 0.06 for b in base])


def _pull_push_env():
    """A stand-in env of two derived steps: ``pull`` framed on a grasp, ``push`` framed on the pull."""
    from types import SimpleNamespace

    step_a = SimpleNamespace(name="pull", perceived=False, frame="grasp", offset=((0.1, 0.0, 0.0), (1.0, 0, 0, 0)),
                             gripper="closed")
    step_b = SimpleNamespace(name="push", perceived=False, frame="pull", offset=((0.0, 0.1, 0.0), (1.0, 0, 0, 0)),
                             gripper="closed")
    steps = {"pull": step_a, "push": step_b}
    u = SimpleNamespace(step_names=["pull", "push"], task_steps=[step_a, step_b], step_by_name=lambda n: steps[n])
    return SimpleNamespace(unwrapped=u)


def test_a_refinement_that_leaves_the_next_step_worse_off_is_not_kept():
    from roboseek_ms.loop.refine_task import harms_next

    base = [1.5708] * 5
    # Microwave Placing's push after a refined pull (its pipeline run): at the door's stop in three
    # validation scenes, shut in two; two standard errors of that loss (0.76) exceed its mean (0.62)
    assert harms_next(base, [1.5708, 0.028, 1.5708, 1.5708, 0.0], 0.05)
    # the next step failing in one scene of five is a loss too
    assert harms_next(base, [1.5708, 1.5708, 1.5708, 1.5708, 0.9], 0.05)
    # a drop below min_gain, or a gain, is not held against the refinement
    assert not harms_next(base, [b - 0.02 for b in base], 0.05)
    assert not harms_next(base, [b + 0.3 for b in base], 0.05)
    assert not harms_next([], [], 0.05)


def _fake_task(monkeypatch, next_after_refined: list[float]):
    """refine_task over a two-step task whose CEM, validation and next step are stand-ins: the
    first step's refinement wins in CEM's scene and in every validation scene; the next step's
    returns after it are ``next_after_refined`` (1.0 after the unrefined keypoint)."""
    from types import SimpleNamespace

    from roboseek_ms.loop import refine_task as rt

    env = _pull_push_env()
    u = env.unwrapped
    frame = (torch.zeros(1, 3), torch.tensor([[1.0, 0, 0, 0]]))
    memory = {"grasp": SimpleNamespace(frame=lambda: frame), "pull": SimpleNamespace(frame=lambda: frame)}

    class Source:
        def __init__(self):
            self.residuals, self.offsets = {}, {n: u.step_by_name(n).offset for n in ("pull", "push")}

        def __call__(self, robot, step, memory):
            return torch.tensor([self.offsets[step.name][0]]), frame[1]

    start = SimpleNamespace(restore=lambda env: None, memory=memory)
    monkeypatch.setattr(rt, "nominal_source", lambda *a, **k: Source())
    monkeypatch.setattr(rt, "sim_pointer", lambda *a, **k: None)
    monkeypatch.setattr(rt, "prepare_step_start", lambda *a, **k: start)
    monkeypatch.setattr(rt, "robot_view", lambda *a, **k: None)
    space = SimpleNamespace(cov=torch.eye(3))

    def refine_step(env, start, space0, basis_p, basis_q, cfg, reacher, pool, progress=True):
        rep = {"return_prior": 1.0, "return_final": 2.0, "return_basis": 1.0, "mean_prior": [0, 0, 0],
               "mean_final": [0, 0, 0], "success_prior": 1.0, "success_final": 1.0, "iterations": 1, "rollouts": 1,
               "wall_time_s": 0.0}
        return SimpleNamespace(report=rep, in_basis=[0.2, 0.0, 0.0], result=SimpleNamespace(space=space))

    monkeypatch.setattr(rt, "refine_step", refine_step)
    monkeypatch.setattr(rt, "validate", lambda env, step, source, refined, reacher, seeds: ([1.0] * 5, [2.0] * 5))
    told = []

    def next_step_returns(env, step, source, refined, reacher, seeds):
        told.append(step.name)
        return ("push", [1.0] * 5, list(next_after_refined)) if step.name == "pull" else (None, [], [])

    monkeypatch.setattr(rt, "next_step_returns", next_step_returns)
    entries, _ = rt.refine_task(env, ["pull"], CEMConfig(m=4, n=1, k=2, max_iters=1), reacher=None, progress=False)
    return entries["pull"], told


def test_refine_task_keeps_a_refinement_only_where_the_next_step_does_not_lose(monkeypatch):
    kept, told = _fake_task(monkeypatch, [1.0, 1.02, 0.99, 1.0, 1.01])
    assert told == ["pull"]
    assert kept["accepted"] and kept["offset"]["position"] == [0.2, 0.0, 0.0]
    assert kept["validation"]["next_step"] == "push" and kept["validation"]["next_return_refined"] == pytest.approx(1.004)
    dropped, _ = _fake_task(monkeypatch, [0.3, 0.31, 0.29, 0.3, 0.3])
    assert not dropped["accepted"]
    assert dropped["offset"]["position"] == [0.1, 0.0, 0.0], "the nominal offset stays"
    assert dropped["validation"]["next_return_refined"] == pytest.approx(0.3)


def test_a_step_cem_cannot_perceive_in_its_scene_keeps_its_unrefined_keypoint_and_the_next_steps_go_on(monkeypatch):
    """Drawer Pick-Out's pipeline stopped in CEM with "keypoint prior: pixel ... lies outside the
    image" (the sim world's banana thrown out of a reconstructed tray): a step whose keypoint
    cannot be perceived in CEM's scene is left unrefined, with the reason, and the steps after it
    are refined; a validation scene where it cannot be perceived keeps no refinement."""
    from roboseek_ms.loop import refine_task as rt
    from roboseek_ms.perception.camera import PerceptionError

    _fake_task(monkeypatch, [1.0] * 5)  # the stand-ins
    real_start = rt.prepare_step_start
    told = []

    def start(env, name, *a, **k):
        if name == "pull":
            raise PerceptionError("keypoint prior: pixel (-193.12, 143.77) lies outside the 320x240 image")
        return real_start(env, name, *a, **k)

    monkeypatch.setattr(rt, "prepare_step_start", start)
    # the env of _fake_task is built inside it; the same two-step task here

    env = _pull_push_env()
    entries, refs = rt.refine_task(env, ["pull", "push"], CEMConfig(m=4, n=1, k=2, max_iters=1), reacher=None,
                                   progress=False, on_step=lambda name, ref, entry: told.append((name, ref is None)))
    assert told == [("pull", True), ("push", False)]
    assert "lies outside the 320x240 image" in entries["pull"]["skipped"] and not entries["pull"]["accepted"]
    assert entries["pull"]["offset"]["position"] == [0.1, 0.0, 0.0] and "pull" not in refs
    assert entries["push"]["accepted"] and "skipped" not in entries["push"]
    # a validation scene that cannot be perceived: the refinement is not kept, and the record says why
    monkeypatch.setattr(rt, "prepare_step_start", real_start)

    def bad_validate(*a, **k):
        raise PerceptionError("keypoint prior: pixel (400.0, 10.0) lies outside the 320x240 image")

    monkeypatch.setattr(rt, "validate", bad_validate)
    entries, _ = rt.refine_task(env, ["push"], CEMConfig(m=4, n=1, k=2, max_iters=1), reacher=None, progress=False)
    assert not entries["push"]["accepted"] and entries["push"]["offset"]["position"] == [0.0, 0.1, 0.0]
    assert "lies outside" in entries["push"]["validation"]["error"]
