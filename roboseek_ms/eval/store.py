"""The benchmark's store: one SQLite file per benchmark folder (``benchmark.sqlite``, WAL mode).

Tables: ``runs`` (one per ``roboseek benchmark`` invocation: git revision, argv, resolved config),
``cells`` (task x robot x method x world x variant x config hash), ``trials`` (one row per trial)
and ``steps`` (one row per task step of a trial). A trial and its steps are written in one
transaction, so a run killed at any point (kill -9 included) leaves whole trials or none; a trial
is keyed by its cell and seed, so re-running skips what is stored (resume) and a cell whose seeds
are all stored is read back, never re-run. The git revision is recorded, not keyed on: a commit
that changes no config reuses the rows.

Failure causes (:func:`step_failure_cause`) come from what the harness records per step: the
judge's predicate, the robot's own ``held`` reading, the control steps against the step's budget,
and the trial's error (docs/benchmark.md).
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

STORE_NAME = "benchmark.sqlite"
SCHEMA_VERSION = 1
VARIANTS = ("full", "no-dr", "no-te")
"""``full``; ``no-dr`` (the actuator trained without domain randomisation) and ``no-te`` (without
the trigonometric joint encoding), the paper's Table 2 ablations."""

FAILURE_CAUSES = ("perception_failure", "not_run", "grasp_missed", "object_dropped", "timeout",
                  "predicate_false", "undone", "ik_infeasible", "collision", "backtrack_loop")
"""The vocabulary of failure causes. The harness derives the first seven; a method that stops a
trial early reports why (``run_trial``'s ``"stopped"``: ReKep's ``backtrack_loop`` or ``timeout``),
which becomes the cause of the step it stopped in (the first it never finished);
``ik_infeasible`` and ``collision`` are reserved."""
METHOD_STOPS = ("timeout", "ik_infeasible", "collision", "backtrack_loop")
"""The causes a method may report for stopping a trial."""

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY, started_at REAL NOT NULL, finished_at REAL, git_rev TEXT, argv TEXT,
    config TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS cells (
    id INTEGER PRIMARY KEY, task TEXT NOT NULL, robot TEXT NOT NULL, method TEXT NOT NULL,
    world TEXT NOT NULL, variant TEXT NOT NULL CHECK (variant IN ('full', 'no-dr', 'no-te')),
    config_hash TEXT NOT NULL, config TEXT NOT NULL,
    UNIQUE (task, robot, method, world, variant, config_hash));
CREATE TABLE IF NOT EXISTS trials (
    id INTEGER PRIMARY KEY, cell_id INTEGER NOT NULL REFERENCES cells(id), run_id INTEGER REFERENCES runs(id),
    task TEXT NOT NULL, robot TEXT NOT NULL, method TEXT NOT NULL, world TEXT NOT NULL, variant TEXT NOT NULL,
    seed INTEGER NOT NULL, config_hash TEXT NOT NULL, git_rev TEXT,
    success INTEGER NOT NULL, error TEXT, failure_cause TEXT, control_steps INTEGER,
    wall_time_s REAL NOT NULL, finished_at REAL NOT NULL, world_draw TEXT, perceived TEXT,
    UNIQUE (cell_id, seed));
CREATE TABLE IF NOT EXISTS steps (
    trial_id INTEGER NOT NULL REFERENCES trials(id), idx INTEGER NOT NULL, name TEXT NOT NULL,
    success INTEGER NOT NULL, keypoint_error_m REAL, control_steps INTEGER, budget INTEGER,
    held INTEGER, actuator_fraction REAL, failure_cause TEXT,
    PRIMARY KEY (trial_id, idx));
"""


@dataclass(frozen=True)
class CellKey:
    task: str
    robot: str
    method: str
    world: str
    variant: str
    config_hash: str

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"cell variant {self.variant!r}; valid: {list(VARIANTS)}")


@dataclass(frozen=True)
class StepInfo:
    """What the step table says of a step (the task's description, no state)."""

    name: str
    gripper: str
    budget: int


def file_sha256(path: Path | str | None) -> str | None:
    if path is None:
        return None
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def canonical_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def config_hash(config: dict) -> str:
    """sha256 of the canonical JSON of ``config`` (sorted keys, no spaces)."""
    return hashlib.sha256(canonical_json(config).encode()).hexdigest()


def step_failure_cause(step: StepInfo, record: dict | None, previous_held: bool, trial_error: str | None,
                       first_missing: bool) -> str | None:
    """Why a step failed, from the harness's record of it (None where the judge passed it).

    In order: ``perception_failure`` (the step never ran and it is the first such: the trial's
    error stopped the robot there), ``not_run`` (a later step the robot never reached),
    ``grasp_missed`` (a grasp step whose fingers closed on nothing: ``held`` false),
    ``object_dropped`` (a closed-gripper step that began holding what the step before held and
    ended holding nothing), ``timeout`` (the step's control steps reached its budget),
    ``predicate_false`` (the step ended on the robot's senses but the judge says it did not do it)."""
    if record is None:
        return "perception_failure" if (first_missing and trial_error) else "not_run"
    if record["success"]:
        return None
    if step.gripper == "open_then_close" and not record["held"]:
        return "grasp_missed"
    if step.gripper == "closed" and previous_held and not record["held"]:
        return "object_dropped"
    if record["control_steps"] >= step.budget:
        return "timeout"
    return "predicate_false"


def step_rows(steps: list[StepInfo], trial: dict) -> list[dict]:
    """One row per step of the task for a trial record (``TaskTrials.run``'s), causes derived."""
    rows, previous_held, missing_seen = [], False, False
    for idx, s in enumerate(steps):
        rec = trial["steps"].get(s.name)
        first_missing = rec is None and not missing_seen
        missing_seen |= rec is None
        cause = step_failure_cause(s, rec, previous_held, trial["error"], first_missing)
        if first_missing and cause == "not_run" and trial.get("method_stop") in METHOD_STOPS:
            cause = trial["method_stop"]  # the method stopped the trial in this step, and said why
        rows.append({"idx": idx, "name": s.name, "success": bool(rec and rec["success"]),
                     "keypoint_error_m": rec["keypoint_error_m"] if rec else None,
                     "control_steps": rec["control_steps"] if rec else None, "budget": s.budget,
                     "held": rec["held"] if rec else None,
                     "actuator_fraction": rec.get("actuator_fraction") if rec else None,
                     "failure_cause": cause})
        previous_held = bool(rec and rec["held"])
    return rows


def trial_failure_cause(trial: dict, rows: list[dict]) -> str | None:
    """The trial's cause: None on success; else the first failed step's cause, or ``undone``
    where every step passed when it ended but the task's final check failed."""
    if trial["success"]:
        return None
    if trial["error"] and not any(r["failure_cause"] == "perception_failure" for r in rows):
        return "perception_failure"
    return next((r["failure_cause"] for r in rows if r["failure_cause"]), "undone")


class Store:
    """The benchmark folder's SQLite file. Only one process writes it (the benchmark's main)."""

    def __init__(self, path: Path | str):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.db = sqlite3.connect(self.path, timeout=30)
        self.db.row_factory = sqlite3.Row
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=NORMAL")  # WAL: a committed trial survives a killed process
        self.db.execute("PRAGMA foreign_keys=ON")
        with self.db:
            self.db.executescript(_SCHEMA)
            self.db.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        got = int(self.db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()[0])
        if got != SCHEMA_VERSION:
            raise ValueError(f"{self.path}: store schema version {got}, this code reads {SCHEMA_VERSION}")

    @classmethod
    def open_existing(cls, path: Path | str) -> "Store":
        if not Path(path).exists():
            raise FileNotFoundError(f"{path}: no benchmark store (run `roboseek benchmark --out` into its folder first)")
        return cls(path)

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ writes
    def begin_run(self, git_rev: str | None, argv: list[str] | None, config: dict) -> int:
        with self.db:
            cur = self.db.execute("INSERT INTO runs (started_at, git_rev, argv, config) VALUES (?, ?, ?, ?)",
                                  (time.time(), git_rev, canonical_json(argv), canonical_json(config)))
        return int(cur.lastrowid)

    def finish_run(self, run_id: int) -> None:
        with self.db:
            self.db.execute("UPDATE runs SET finished_at = ? WHERE id = ?", (time.time(), run_id))

    def cell(self, key: CellKey, config: dict) -> int:
        with self.db:
            self.db.execute("INSERT OR IGNORE INTO cells (task, robot, method, world, variant, config_hash, config) "
                            "VALUES (?, ?, ?, ?, ?, ?, ?)",
                            (key.task, key.robot, key.method, key.world, key.variant, key.config_hash,
                             canonical_json(config)))
        return int(self.db.execute("SELECT id FROM cells WHERE task=? AND robot=? AND method=? AND world=? AND "
                                   "variant=? AND config_hash=?", (key.task, key.robot, key.method, key.world,
                                                                   key.variant, key.config_hash)).fetchone()[0])

    def add_trial(self, cell_id: int, key: CellKey, run_id: int | None, git_rev: str | None, steps: list[StepInfo],
                  trial: dict, wall_time_s: float) -> bool:
        """Write one trial and its steps in one transaction; False where the cell already holds
        that seed (nothing written)."""
        rows = step_rows(steps, trial)
        cause = trial_failure_cause(trial, rows)
        with self.db:
            cur = self.db.execute(
                "INSERT OR IGNORE INTO trials (cell_id, run_id, task, robot, method, world, variant, seed, config_hash, "
                "git_rev, success, error, failure_cause, control_steps, wall_time_s, finished_at, world_draw, perceived) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (cell_id, run_id, key.task, key.robot, key.method, key.world, key.variant, int(trial["seed"]),
                 key.config_hash, git_rev, int(bool(trial["success"])), trial["error"], cause,
                 trial.get("control_steps"), float(wall_time_s), time.time(),
                 canonical_json(trial.get("world_draw")), canonical_json(trial.get("perceived"))))
            if cur.rowcount == 0:
                return False
            tid = cur.lastrowid
            self.db.executemany(
                "INSERT INTO steps (trial_id, idx, name, success, keypoint_error_m, control_steps, budget, held, "
                "actuator_fraction, failure_cause) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [(tid, r["idx"], r["name"], int(r["success"]), r["keypoint_error_m"], r["control_steps"], r["budget"],
                  None if r["held"] is None else int(r["held"]), r["actuator_fraction"], r["failure_cause"])
                 for r in rows])
        return True

    # ------------------------------------------------------------------ reads
    def stored_seeds(self, cell_id: int) -> set[int]:
        return {int(r[0]) for r in self.db.execute("SELECT seed FROM trials WHERE cell_id = ?", (cell_id,))}

    def cells(self) -> list[dict]:
        """Every cell with its trial count and successes."""
        q = ("SELECT c.id, c.task, c.robot, c.method, c.world, c.variant, c.config_hash, c.config, "
             "COUNT(t.id) AS n, COALESCE(SUM(t.success), 0) AS k FROM cells c LEFT JOIN trials t ON t.cell_id = c.id "
             "GROUP BY c.id ORDER BY c.task, c.robot, c.method, c.world, c.variant, c.id")
        return [dict(r) for r in self.db.execute(q)]

    def step_counts(self, cell_id: int) -> list[dict]:
        """Per step of a cell: name, trials, successes and the failure causes' counts."""
        out = []
        for r in self.db.execute("SELECT s.idx, s.name, COUNT(*) AS n, SUM(s.success) AS k FROM steps s JOIN trials t "
                                 "ON s.trial_id = t.id WHERE t.cell_id = ? GROUP BY s.idx, s.name ORDER BY s.idx",
                                 (cell_id,)):
            causes = {c: int(m) for c, m in self.db.execute(
                "SELECT s.failure_cause, COUNT(*) FROM steps s JOIN trials t ON s.trial_id = t.id WHERE t.cell_id = ? "
                "AND s.idx = ? AND s.failure_cause IS NOT NULL GROUP BY s.failure_cause", (cell_id, r["idx"]))}
            out.append({"idx": int(r["idx"]), "name": r["name"], "n": int(r["n"]), "k": int(r["k"]), "causes": causes})
        return out

    def trial_causes(self, cell_id: int) -> dict[str, int]:
        return {c: int(m) for c, m in self.db.execute(
            "SELECT failure_cause, COUNT(*) FROM trials WHERE cell_id = ? AND failure_cause IS NOT NULL "
            "GROUP BY failure_cause", (cell_id,))}

    def count(self, table: str) -> int:
        if table not in ("runs", "cells", "trials", "steps"):
            raise ValueError(f"unknown table {table!r}")
        return int(self.db.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0])


__all__ = ["CellKey", "FAILURE_CAUSES", "STORE_NAME", "StepInfo", "Store", "VARIANTS", "canonical_json",
           "config_hash", "file_sha256", "step_failure_cause", "step_rows", "trial_failure_cause"]
