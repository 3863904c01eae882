"""``roboseek benchmark``: tasks x robots x methods x worlds x variants x trials into one SQLite
store per benchmark folder (:mod:`roboseek_ms.eval.store`), then Table 1, Table 2 and Fig. 5 from
the store (:mod:`roboseek_ms.eval.tables`).

Every trial is the harness's (:class:`~roboseek_ms.eval.task.TaskTrials`, what ``roboseek eval``
runs): the same seeds (trial i of every cell uses ``--seed + i``), prior, noise, budgets and judge
for every method, under the boundary. Trials are stored as they finish; a killed run resumes where
it stopped, and a cell whose trials are all stored is read back. ``--workers N`` runs trials in N
local processes (spawned; each builds its own env), ``--ray ADDRESS`` as Ray tasks on an existing Ray
cluster (the optional ``ray`` extra, imported only then); the main process alone writes the store.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

from roboseek_ms.eval.methods import load_method, method_names, resolve_reacher
from roboseek_ms.keypoints.attention_file import read_attention_variant
from roboseek_ms.eval.store import STORE_NAME, VARIANTS, CellKey, StepInfo, Store, config_hash, file_sha256
from roboseek_ms.eval.tables import write_tables
from roboseek_ms.eval.task import EvalCmd, TaskTrials
from roboseek_ms.rl.runner import git_revision
from roboseek_ms.tasks.registry import check_env_id, check_robot_uid, task_class, task_ids
from roboseek_ms.tasks.world import check_world
from roboseek_ms.utils.flags import PositiveInt
from roboseek_ms.utils.io import read_json

QUICK = {"tasks": ("RoboSeek-DrawerPlacing-v1",), "methods": ("planner", "roboseek"), "worlds": ("proxy-real",),
         "variants": ("full",), "trials": 3}
"""The ``--quick`` preset (about 5 minutes on a 2-core machine with both methods)."""
ABLATIONS = {"no-dr": "the actuator trained without domain randomisation",
             "no-te": "the actuator trained without the trigonometric joint encoding"}


@dataclass(frozen=True)
class BenchmarkCmd:
    """Run the benchmark's cells into DIR/benchmark.sqlite (resuming), then write Table 1, Table 2
    and Fig. 5 (Markdown, CSV, PNG) into DIR from the store."""

    out: Path
    """The benchmark folder: its store (benchmark.sqlite) and its tables."""
    quick: bool = False
    """The small preset: DrawerPlacing, planner and roboseek (roboseek only with --attention),
    proxy-real, full, 3 trials; it replaces --tasks, --methods, --worlds, --variants and --trials."""
    tables_only: bool = False
    """Run nothing: write the tables from the store alone."""
    tasks: tuple[str, ...] = ()
    """Task env ids (default: every long-horizon task)."""
    robots: tuple[str, ...] = ()
    """Robot uids (default: each task's supported robots); a task skips a robot it does not support."""
    methods: tuple[str, ...] = ()
    """Methods (default: every registered one)."""
    worlds: tuple[str, ...] = ("proxy-real",)
    """proxy-real, sim (with --packages-dir) and/or library."""
    variants: tuple[str, ...] = ("full",)
    """full; no-dr and no-te (Table 2's ablations: the per-step actuators trained without domain
    randomisation, or without the trigonometric joint encoding) run roboseek alone, driven by the
    actuators that --attention-no-dr / --attention-no-te name (``roboseek pipeline --reacher actuator
    --actuator-variant V``)."""
    trials: PositiveInt = 20
    seed: int = 10_000
    workers: PositiveInt = 1
    """Local processes that run trials (spawned; each builds its own env)."""
    ray: str | None = None
    """Run the trials as Ray tasks on an existing Ray cluster at this address (``host:port``,
    ``ray://host:port``, ``auto``; ``local`` starts a fresh local instance); one CPU per task,
    each Ray worker builds its own env. Needs the ``ray`` extra (``pip install roboseek-ms[ray]``);
    replaces --workers."""
    attention: tuple[Path, ...] = ()
    """roboseek's attention files (``roboseek pipeline``'s), one per task and robot: each file's
    ``env`` and ``robot`` fields say which cells it is for (one file without them is for every
    task); a task without one runs no roboseek cell (a line says so)."""
    attention_no_dr: tuple[Path, ...] = ()
    """The attention files of ``--actuator-variant no-dr`` pipeline runs (the no-dr variant's cells)."""
    attention_no_te: tuple[Path, ...] = ()
    """The attention files of ``--actuator-variant no-te`` pipeline runs (the no-te variant's cells)."""
    packages_dir: Path | None = None
    """Reconstructed packages for the sim world."""
    reacher: str = "attention"
    """roboseek's reacher in the full variant's cells: attention (each attention file's per-step
    actuators where it names them, else IK), ik, auto or actuator."""
    checkpoint: Path | None = None
    pixel_noise: float = 4.0
    wrong_part_prob: float = 0.1
    robot_gap: bool = True
    registration: bool = True
    progress: bool = True

    def __post_init__(self):
        for field in ("attention", "attention_no_dr", "attention_no_te"):  # one file, or several
            value = getattr(self, field)
            value = () if value is None else (value,) if isinstance(value, (str, Path)) else value
            object.__setattr__(self, field, tuple(Path(f) for f in value))
        if self.tables_only:
            return
        for field in ("attention", "attention_no_dr", "attention_no_te"):
            flag = "--" + field.replace("_", "-")
            for f in getattr(self, field):
                if not f.is_file():
                    raise FileNotFoundError(f"{flag} {f}: no such file")
            attention_targets(getattr(self, field), flag)  # two files for one task and robot are refused
        for v in self.resolved("variants"):
            if v not in VARIANTS:
                raise ValueError(f"--variants: unknown variant {v!r}; valid: {list(VARIANTS)}")
            if v in ABLATIONS:
                flag = f"--attention-{v}"
                files = self.variant_files(v)
                if not files:
                    raise ValueError(f"--variants {v}: Table 2's ablation ({ABLATIONS[v]}) needs {flag} FILE, the "
                                     f"attention file of `roboseek pipeline --reacher actuator --actuator-variant {v}`")
                for f in files:
                    got = read_attention_variant(f)
                    if got != v:
                        raise ValueError(f"{flag} {f}: its per-step actuators are "
                                         f"{'absent' if got is None else 'the ' + repr(got) + ' variant'}, not {v!r} "
                                         f"(field 'actuator_variant'; `roboseek pipeline --actuator-variant {v}` writes one)")
        for w in self.resolved("worlds"):
            check_world(w)
        if "sim" in self.resolved("worlds") and self.packages_dir is None:
            raise ValueError("--worlds sim needs --packages-dir (the reconstructed packages)")
        for m in self.resolved("methods"):
            if m not in method_names():
                raise ValueError(f"--methods: unknown method {m!r}; valid: {method_names()}")
        for t in self.resolved("tasks"):
            check_env_id(t)
        for r in self.robots:
            check_robot_uid(r)
        if self.ray is not None and not str(self.ray).strip():
            raise ValueError("--ray: give the Ray cluster's address (host:port, ray://host:port, auto or local)")
        if self.ray is not None:
            import_ray()

    def variant_files(self, variant: str) -> tuple[Path, ...]:
        """roboseek's attention files for a variant's cells."""
        return {"full": self.attention, "no-dr": self.attention_no_dr, "no-te": self.attention_no_te}[variant]

    def variant_attention(self, variant: str, task: str, robot: str) -> Path | None:
        """roboseek's attention file for a variant's cells of ``task`` on ``robot`` (None: none given)."""
        flag = "--attention" + ("" if variant == "full" else f"-{variant}")
        targets = attention_targets(self.variant_files(variant), flag)
        return targets.get((task, robot), targets.get((None, None)))

    def resolved(self, field: str):
        """A field after --quick and the defaults."""
        if self.quick and field in QUICK:
            return QUICK[field]
        value = getattr(self, field)
        if field == "tasks" and not value:
            return tuple(task_ids())
        if field == "methods" and not value:
            return tuple(method_names())
        return value


@dataclass(frozen=True)
class CellPlan:
    key: CellKey
    config: dict
    """What the config hash covers: the method and its files (by content), the reacher and the
    harness's trial conditions (prior noise, robot gap, packages)."""
    cmd: EvalCmd


def attention_targets(files: tuple[Path, ...], flag: str = "--attention") -> dict[tuple, Path]:
    """{(env id, robot uid): file} from each attention file's ``env`` and ``robot`` fields
    (``roboseek pipeline`` writes both); a file without ``env`` is for every task, ``(None, None)``,
    and then must be the only one. Two files for one task and robot are refused, naming both."""
    out: dict[tuple, Path] = {}
    for f in files:
        d = read_json(Path(f))
        env, robot = d.get("env"), d.get("robot")
        if env is not None and not isinstance(env, str):
            raise ValueError(f"{flag} {f}: field 'env' must be a task id, got {env!r}")
        key = (None, None) if env is None else (env, robot)
        if env is not None:
            check_env_id(env)
            if robot is None:
                raise ValueError(f"{flag} {f}: field 'robot' is missing (the file names env {env!r}); "
                                 f"`roboseek pipeline` writes both")
        if key in out:
            what = "every task" if env is None else f"{env} on {robot}"
            raise ValueError(f"{flag}: {out[key]} and {f} are both for {what}; give one file per task and robot")
        out[key] = Path(f)
    if (None, None) in out and len(out) > 1:
        raise ValueError(f"{flag} {out[(None, None)]}: a file without field 'env' is for every task, so it must be "
                         f"the only one; it was given beside {[str(v) for k, v in out.items() if k != (None, None)]}")
    return out


def _packages_hash(env_id: str, root: Path | None) -> str | None:
    if root is None:
        return None
    return config_hash({c: file_sha256(Path(root) / c / "asset.json") for c in task_class(env_id).SPEC.objects})


def method_config(cfg: BenchmarkCmd, task: str, method: str, world: str, variant: str = "full",
                  robot: str | None = None) -> dict:
    """The canonical config a cell's hash is taken over (files by their sha256, never by path)."""
    robot = robot or task_class(task).SUPPORTED_ROBOTS[0]
    attention = cfg.variant_attention(variant, task, robot) if method == "roboseek" else None
    conf = {"method": method, "attention_sha256": file_sha256(attention), "reacher": cell_reacher(cfg, variant, attention),
            "checkpoint_sha256": file_sha256(cfg.checkpoint), "registration": cfg.registration,
            "pixel_noise": cfg.pixel_noise, "wrong_part_prob": cfg.wrong_part_prob,
            "robot_gap": cfg.robot_gap if world == "proxy-real" else None,
            "packages_sha256": _packages_hash(task, cfg.packages_dir) if world == "sim" else None}
    # a method's own files (rekep: the task's constraint program), where it names a digest of them
    digest = getattr(load_method(method), "config_digest", None) if method != "roboseek" else None
    if digest is not None and (d := digest(task)) is not None:
        conf["method_files_sha256"] = d
    return conf


def cell_reacher(cfg: BenchmarkCmd, variant: str, attention: Path | None = None) -> str:
    """An ablation's cells are driven by its actuators; the full variant's by --reacher, resolved
    against the cell's attention file (``"attention"``: its actuators where it names them, else
    IK; the same name, and so the same config hash, as the reacher given outright)."""
    return "actuator" if variant in ABLATIONS else resolve_reacher(cfg.reacher, attention)


def plan(cfg: BenchmarkCmd, log=print) -> list[CellPlan]:
    """The cells to run, in order (task, robot, method, world, variant)."""
    cells = []
    methods = list(cfg.resolved("methods"))
    if "roboseek" in methods and all(not cfg.variant_files(v) for v in cfg.resolved("variants")):
        log("roboseek skipped: it needs --attention FILE (roboseek pipeline's); without one it would be the "
            "prior alone, which is the planner")
        methods.remove("roboseek")
    told: set = set()
    for task in cfg.resolved("tasks"):
        supported = list(task_class(task).SUPPORTED_ROBOTS)
        for robot in (cfg.robots or supported):
            if robot not in supported:
                log(f"{task}: robot {robot} not supported (supported: {supported}); skipped")
                continue
            for method in methods:
                for world in cfg.resolved("worlds"):
                    for variant in cfg.resolved("variants"):
                        if variant in ABLATIONS and method != "roboseek":
                            continue  # the ablations are of roboseek's actuator
                        attention = cfg.variant_attention(variant, task, robot) if method == "roboseek" else None
                        if method == "roboseek" and attention is None:
                            if cfg.variant_files(variant) and (task, robot, variant) not in told:
                                told.add((task, robot, variant))
                                flag = "--attention" + ("" if variant == "full" else f"-{variant}")
                                log(f"{task} {robot}: roboseek ({variant}) skipped: no {flag} file is for this task "
                                    f"and robot (`roboseek pipeline --task ... --robot {robot}` writes one)")
                            continue
                        conf = method_config(cfg, task, method, world, variant, robot)
                        cmd = EvalCmd(env=task, robot=robot, method=method, world=world, trials=cfg.resolved("trials"),
                                      seed=cfg.seed, attention=attention, packages_dir=cfg.packages_dir,
                                      reacher=cell_reacher(cfg, variant, attention), checkpoint=cfg.checkpoint,
                                      pixel_noise=cfg.pixel_noise, wrong_part_prob=cfg.wrong_part_prob,
                                      robot_gap=cfg.robot_gap, registration=cfg.registration, progress=False)
                        cells.append(CellPlan(CellKey(task, robot, method, world, variant, config_hash(conf)), conf, cmd))
    return cells


class _TrialRunner:
    """Holds one cell's harness at a time (a worker's, or the main process's with one worker)."""

    def __init__(self):
        self.cmd: EvalCmd | None = None
        self.trials: TaskTrials | None = None

    def __call__(self, cmd: EvalCmd, i: int) -> tuple[dict, list[StepInfo], float]:
        if cmd != self.cmd:
            self.close()
            self.trials, self.cmd = TaskTrials(cmd), cmd
        t = time.time()
        trial = self.trials.run(i)
        steps = [StepInfo(s.name, s.gripper, int(s.budget)) for s in self.trials.task_steps]
        return trial, steps, time.time() - t

    def close(self) -> None:
        if self.trials is not None:
            self.trials.close()
        self.trials = self.cmd = None


_WORKER: _TrialRunner | None = None
"""A worker process's runner (one per spawned process, so that its env is built once per cell)."""


def _exit_with_parent(parent: int) -> None:
    """A worker's watchdog: a benchmark killed with -9 takes its workers with it (they would
    otherwise run their queued trials into a closed pipe)."""

    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _worker_trial(cmd: EvalCmd, i: int):
    global _WORKER
    if _WORKER is None:
        _WORKER = _TrialRunner()
    return _WORKER(cmd, i)


def import_ray():
    """Ray, imported only when --ray is given (an optional extra)."""
    try:
        import ray
    except ImportError as e:
        raise ValueError(f"--ray: Ray is not installed ({e}); install the extra: pip install 'roboseek-ms[ray]'") from None
    return ray


def _run_on_ray(address: str, todo: list, store_one, log=print) -> None:
    """Every trial of ``todo`` as a Ray task (one CPU each) on the cluster at ``address``; the
    results are stored here, in the driver, as they finish."""
    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    try:
        log(f"{len(todo)} trials as Ray tasks on {address} ({int(ray.cluster_resources().get('CPU', 0))} CPUs)")
        task = ray.remote(num_cpus=1, max_retries=0)(_worker_trial)
        refs = {task.remote(c.cmd, i): (c, cid) for c, cid, i in todo}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                c, cid = refs[ref]
                store_one(c, cid, ray.get(ref))
    finally:
        if started:
            ray.shutdown()


def run_cells(cfg: BenchmarkCmd, store: Store, cells: list[CellPlan], run_id: int, git_rev: str, log=print) -> dict:
    """Run every stored-missing trial of ``cells`` into ``store``; returns counts."""
    from tqdm.auto import tqdm

    todo = []
    for c in cells:
        cid = store.cell(c.key, c.config)
        have = store.stored_seeds(cid)
        missing = [i for i in range(c.cmd.trials) if c.cmd.seed + i not in have]
        name = f"{c.key.task} {c.key.robot} {c.key.method} {c.key.world} {c.key.variant} {c.key.config_hash[:8]}"
        if not missing:
            log(f"{name}: {c.cmd.trials} trials read back from the store")
        elif len(missing) < c.cmd.trials:
            log(f"{name}: resuming, {c.cmd.trials - len(missing)} stored, {len(missing)} to run")
        todo += [(c, cid, i) for i in missing]
    bar = tqdm(total=len(todo), disable=not cfg.progress, desc="benchmark", unit="trial", file=sys.stderr)
    written = 0

    def store_one(c, cid, result):
        nonlocal written
        trial, steps, wall = result
        written += store.add_trial(cid, c.key, run_id, git_rev, steps, trial, wall)
        bar.update(1)
        bar.set_postfix(cell=f"{c.key.method}/{c.key.world}", success=int(trial["success"]))

    try:
        if cfg.ray is not None and todo:
            _run_on_ray(cfg.ray, todo, store_one, log)
        elif cfg.workers == 1 or len(todo) <= 1:
            runner = _TrialRunner()
            try:
                for c, cid, i in todo:
                    store_one(c, cid, runner(c.cmd, i))
            finally:
                runner.close()
        else:
            with ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn"), initializer=_exit_with_parent,
                                     initargs=(os.getpid(),)) as pool:
                futures = {pool.submit(_worker_trial, c.cmd, i): (c, cid) for c, cid, i in todo}
                for f in as_completed(futures):
                    c, cid = futures[f]
                    store_one(c, cid, f.result())
    finally:
        bar.close()
    return {"cells": len(cells), "trials_run": written, "trials_planned": len(todo)}


def run_benchmark(cfg: BenchmarkCmd, argv: list[str] | None = None, log=print) -> dict:
    """Run (unless ``--tables-only``) and write the tables; returns a summary dict."""
    out = Path(cfg.out)
    t0 = time.time()
    if cfg.tables_only:
        with Store.open_existing(out / STORE_NAME) as store:
            paths = write_tables(store, out)
            counts = {t: store.count(t) for t in ("cells", "trials", "steps")}
        return {"out": str(out), "tables": sorted(str(p) for p in paths.values()), "counts": counts,
                "wall_time_s": time.time() - t0}
    cells = plan(cfg, log)
    rev = git_revision()
    with Store(out / STORE_NAME) as store:
        def plain(v):
            return str(v) if isinstance(v, Path) else [plain(x) for x in v] if isinstance(v, (tuple, list)) else v

        run_id = store.begin_run(rev, argv, {k: plain(v) for k, v in asdict(cfg).items()})
        done = run_cells(cfg, store, cells, run_id, rev, log)
        store.finish_run(run_id)
        paths = write_tables(store, out)
        counts = {t: store.count(t) for t in ("cells", "trials", "steps")}
    return {"out": str(out), **done, "counts": counts, "tables": sorted(str(p) for p in paths.values()),
            "git_rev": rev, "wall_time_s": time.time() - t0}


def summary(rep: dict) -> str:
    ran = f"{rep['trials_run']} trials run over {rep['cells']} cells; " if "trials_run" in rep else ""
    c = rep["counts"]
    return (f"benchmark {rep['out']}: {ran}store holds {c['cells']} cells, {c['trials']} trials, {c['steps']} steps; "
            f"tables in {rep['out']} ({rep['wall_time_s']:.0f} s)")


__all__ = ["BenchmarkCmd", "QUICK", "method_config", "plan", "run_benchmark", "run_cells", "summary"]
