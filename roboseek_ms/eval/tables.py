"""The paper's Table 1, Table 2 and Fig. 5 from the benchmark's store alone, beside the paper's
numbers: Markdown, CSV and PNG bar charts with 95 % Wilson intervals.

- **Table 1**: per task and robot, roboseek's proxy-real success (``full`` variant) beside the
  paper's real-robot figure;
- **Table 2**: per task and robot, roboseek's sim / proxy-real / w/o DR / w/o TE beside the paper's
  (the paper gives them for Barbecue, Pour Milk, Scoop Cereal and Pour Food);
- **Fig. 5**: per task, per method and step, the per-step success counts (proxy-real, ``full``),
  as the paper counts them over 10 trials.

A cell the store lacks is written as "missing" (with what would fill it); a cell stored under
several configs (say two attention files) gets one row per config hash.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from roboseek_ms.eval.store import Store
from roboseek_ms.tasks.registry import task_ids

Z95 = 1.959963984540054

PAPER_REAL = {("DrawerPlacing", "kinova_gen3"): 80, ("DrawerPlacing", "piper"): 85,
              ("OvenPlacing", "kinova_gen3"): 85, ("MicrowavePlacing", "piper"): 85,
              ("Barbecue", "kinova_gen3"): 70, ("PourMilk", "kinova_gen3"): 90,
              ("ScoopCereal", "kinova_gen3"): 75, ("PourFood", "kinova_gen3"): 60}
"""The paper's Table 1 (real robots, 20 trials each), % success."""
PAPER_TABLE2 = {("Barbecue", "kinova_gen3"): (90, 70, 20, 30), ("PourMilk", "kinova_gen3"): (95, 90, 50, 45),
                ("ScoopCereal", "kinova_gen3"): (90, 75, 40, 40), ("PourFood", "kinova_gen3"): (80, 60, 20, 35)}
"""The paper's Table 2: sim, real, real w/o DR, real w/o TE, % success."""
TABLE2_COLUMNS = (("sim", "full", "sim"), ("proxy-real", "full", "proxy-real"),
                  ("proxy-real", "no-dr", "proxy-real w/o DR"), ("proxy-real", "no-te", "proxy-real w/o TE"))
"""(our world, our variant, the column: the paper's sim, real, w/o DR, w/o TE in that order)."""


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of k successes in n trials (default 95 %); (0, 1) for n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def task_name(env_id: str) -> str:
    """``RoboSeek-DrawerPlacing-v1`` -> ``DrawerPlacing``."""
    parts = env_id.split("-")
    return parts[1] if len(parts) >= 3 else env_id


def _pct(k: int, n: int) -> str:
    lo, hi = wilson(k, n)
    return f"{100 * k / n:.0f} % ({k}/{n}; 95 % CI {100 * lo:.0f}-{100 * hi:.0f})"


def _paper(v) -> str:
    return "-" if v is None else f"{v} %"


def _md(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
    return "\n".join(lines)


def _write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def _by(cells: list[dict], **match) -> list[dict]:
    return [c for c in cells if all(c[k] == v for k, v in match.items()) and c["n"] > 0]


def _label(c: dict, several: bool) -> str:
    return f"{c['method']}@{c['config_hash'][:8]}" if several else c["method"]


def _tasks(cells: list[dict]) -> list[tuple[str, str]]:
    return sorted({(c["task"], c["robot"]) for c in cells})


def table1(cells: list[dict]) -> tuple[list[str], list[list], list[dict]]:
    header = ["task", "robot", "roboseek proxy-real", "config", "paper real (Table 1)", "k", "n", "ci_low", "ci_high"]
    rows, bars = [], []
    for task, robot in _tasks(cells):
        paper = PAPER_REAL.get((task_name(task), robot))
        found = _by(cells, task=task, robot=robot, method="roboseek", world="proxy-real", variant="full")
        if not found:
            rows.append([task, robot, "missing: no roboseek proxy-real trials", "", _paper(paper), "", "", "", ""])
        for c in found:
            lo, hi = wilson(c["k"], c["n"])
            rows.append([task, robot, _pct(c["k"], c["n"]), c["config_hash"][:12], _paper(paper), c["k"], c["n"],
                         round(lo, 4), round(hi, 4)])
            bars.append({"label": f"{task_name(task)}\n{robot}", "k": c["k"], "n": c["n"], "paper": paper})
    return header, rows, bars


def table2(cells: list[dict]) -> tuple[list[str], list[list], list[dict]]:
    header = ["task", "robot", "column", "roboseek", "config", "paper", "k", "n", "ci_low", "ci_high"]
    rows, bars = [], []
    keys = sorted(set(_tasks(cells)) | {(f"RoboSeek-{t}-v1", r) for t, r in PAPER_TABLE2})
    for task, robot in keys:
        paper = PAPER_TABLE2.get((task_name(task), robot))
        for j, (world, variant, col) in enumerate(TABLE2_COLUMNS):
            p = None if paper is None else paper[j]
            found = _by(cells, task=task, robot=robot, method="roboseek", world=world, variant=variant)
            if not found:
                why = (f"missing: no roboseek {world} / {variant} trials" if _by(cells, task=task, robot=robot)
                       else "missing: no trials of this task and robot in the store" if task in task_ids()
                       else "missing: the task is not built yet")
                rows.append([task, robot, col, why, "", _paper(p), "", "", "", ""])
            for c in found:
                lo, hi = wilson(c["k"], c["n"])
                rows.append([task, robot, col, _pct(c["k"], c["n"]), c["config_hash"][:12], _paper(p), c["k"], c["n"],
                             round(lo, 4), round(hi, 4)])
                bars.append({"label": f"{task_name(task)}\n{col}", "k": c["k"], "n": c["n"], "paper": p})
    return header, rows, bars


def fig5(store: Store, cells: list[dict]) -> tuple[list[str], list[list], dict]:
    header = ["task", "robot", "method", "config", "step", "successes", "trials", "ci_low", "ci_high", "failure causes"]
    rows, series = [], {}
    for task, robot in _tasks(cells):
        found = _by(cells, task=task, robot=robot, world="proxy-real", variant="full")
        if not found:
            rows.append([task, robot, "missing: no proxy-real trials", "", "", "", "", "", "", ""])
            continue
        methods = [c["method"] for c in found]
        for c in found:
            label = _label(c, methods.count(c["method"]) > 1)
            for s in store.step_counts(c["id"]):
                lo, hi = wilson(s["k"], s["n"])
                causes = ", ".join(f"{k} {v}" for k, v in sorted(s["causes"].items()))
                rows.append([task, robot, label, c["config_hash"][:12], s["name"], s["k"], s["n"],
                             round(lo, 4), round(hi, 4), causes])
                series.setdefault((task, robot), {}).setdefault(label, []).append((s["name"], s["k"], s["n"]))
    return header, rows, series


def _bar_chart(path: Path, bars: list[dict], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(5.5, 1.3 * len(bars) + 1.5), 3.8))
    if not bars:
        ax.text(0.5, 0.5, "no stored cells", ha="center", va="center", transform=ax.transAxes)
    for i, b in enumerate(bars):
        p = b["k"] / b["n"]
        lo, hi = wilson(b["k"], b["n"])
        ax.bar(i, 100 * p, color="tab:blue", width=0.6, label="ours (95 % Wilson)" if i == 0 else None)
        ax.errorbar(i, 100 * p, yerr=[[max(0.0, 100 * (p - lo))], [max(0.0, 100 * (hi - p))]], color="k", capsize=4)
        if b["paper"] is not None:
            ax.scatter(i, b["paper"], marker="D", color="tab:red", zorder=3,
                       label="paper" if not any(x["paper"] is not None for x in bars[:i]) else None)
    ax.set_xticks(range(len(bars)), [b["label"] for b in bars], fontsize=8)
    ax.set_xlim(-0.75, max(len(bars), 1) - 0.25)
    ax.set_ylim(0, 125)
    ax.set_yticks(range(0, 101, 20))
    ax.set_ylabel("success %")
    ax.set_title(title, fontsize=10)
    if bars:
        ax.legend(fontsize=8, loc="upper right", ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fig5_chart(path: Path, series: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = list(series.items()) or [(("", ""), {})]
    fig, axes = plt.subplots(1, len(panels), figsize=(6.0 * len(panels), 3.8), squeeze=False)
    for ax, ((task, robot), methods) in zip(axes[0], panels):
        if not methods:
            ax.text(0.5, 0.5, "no stored proxy-real cells", ha="center", va="center", transform=ax.transAxes)
            continue
        names = [s for s, _, _ in next(iter(methods.values()))]
        width = 0.8 / len(methods)
        for j, (label, steps) in enumerate(methods.items()):
            xs = [i + (j - (len(methods) - 1) / 2) * width for i in range(len(steps))]
            ks = [k for _, k, _ in steps]
            err = [[max(0.0, k - n * wilson(k, n)[0]) for _, k, n in steps],
                   [max(0.0, n * wilson(k, n)[1] - k) for _, k, n in steps]]
            ax.bar(xs, ks, width=width, label=f"{label} (n={steps[0][2]})")
            ax.errorbar(xs, ks, yerr=err, fmt="none", color="k", capsize=3)
        ax.set_xticks(range(len(names)), names, rotation=20, fontsize=8)
        n_max = max(st[0][2] for st in methods.values())
        ax.set_ylim(0, 1.3 * n_max)
        ax.set_ylabel("successful trials")
        ax.set_title(f"{task_name(task)} ({robot}), proxy-real", fontsize=10)
        ax.legend(fontsize=8, loc="upper right", ncol=len(methods))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_tables(store: Store, out: Path) -> dict[str, Path]:
    """Table 1, Table 2 and Fig. 5 from ``store`` into ``out``: ``table1.{md,csv,png}``,
    ``table2.{md,csv,png}``, ``fig5.{md,csv,png}`` and ``tables.md`` (all three). Returns the paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cells = store.cells()
    h1, r1, b1 = table1(cells)
    h2, r2, b2 = table2(cells)
    h5, r5, s5 = fig5(store, cells)
    md = {
        "table1": ("Table 1: proxy-real success of roboseek per task, beside the paper's real robot", h1[:5], r1),
        "table2": ("Table 2: roboseek in sim / proxy-real / w/o DR / w/o TE, beside the paper", h2[:6], r2),
        "fig5": ("Fig. 5: per-step success counts per method (proxy-real, full)", h5, r5),
    }
    paths = {}
    for name, (title, header, rows) in md.items():
        text = f"## {title}\n\n" + _md(header, [r[:len(header)] for r in rows]) + "\n"
        (out / f"{name}.md").write_text(text)
        paths[f"{name}.md"] = out / f"{name}.md"
    for name, header, rows in (("table1", h1, r1), ("table2", h2, r2), ("fig5", h5, r5)):
        _write_csv(out / f"{name}.csv", header, rows)
        paths[f"{name}.csv"] = out / f"{name}.csv"
    _bar_chart(out / "table1.png", b1, "Table 1: roboseek in proxy-real (bars), the paper's real robot (diamonds)")
    _bar_chart(out / "table2.png", b2, "Table 2: roboseek per world and ablation, the paper's (diamonds)")
    _fig5_chart(out / "fig5.png", s5)
    for n in ("table1", "table2", "fig5"):
        paths[f"{n}.png"] = out / f"{n}.png"
    (out / "tables.md").write_text("\n".join((out / f"{n}.md").read_text() for n in ("table1", "table2", "fig5")))
    paths["tables.md"] = out / "tables.md"
    return paths


__all__ = ["PAPER_REAL", "PAPER_TABLE2", "table1", "table2", "fig5", "wilson", "write_tables"]
