"""The dependency order of DESIGN.md ("Layout"), read from every import, inside functions too."""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1] / "roboseek_ms"
LAYERS = {"_no_prompt": 0, "utils": 0, "agents": 1, "reconstruct": 1, "keypoints": 2, "rewardgen": 2, "perception": 3, "tasks": 3,
          "policy": 4, "rl": 4, "execute": 5, "cem": 6, "loop": 7, "eval": 8, "cli": 9}


def _imports():
    mods = {".".join(p.relative_to(ROOT.parent).with_suffix("").parts).removesuffix(".__init__"): p
            for p in ROOT.rglob("*.py")}
    graph = {m: set() for m in mods}
    edges = []
    for m, p in mods.items():
        for n in ast.walk(ast.parse(p.read_text())):
            if isinstance(n, ast.ImportFrom) and (n.module or "").startswith("roboseek_ms"):
                for a in n.names:
                    target = f"{n.module}.{a.name}" if f"{n.module}.{a.name}" in mods else n.module
                    graph[m].add(target)
                    edges.append((m, target, p, n.lineno))
    return mods, graph, edges


def test_no_import_runs_up_the_layers():
    _, _, edges = _imports()
    bad = []
    for src, dst, path, line in edges:
        a, b = src.split("."), dst.split(".")
        if len(a) < 2 or len(b) < 2:
            continue  # the package's own __init__ (registration) imports what it registers
        la, lb = LAYERS.get(a[1]), LAYERS.get(b[1])
        if la is not None and lb is not None and lb > la:
            bad.append(f"{path.relative_to(ROOT.parent)}:{line}: {a[1]} -> {dst}")
    assert not bad, "imports that run up DESIGN.md's order:\n" + "\n".join(bad)


def test_every_area_has_a_layer():
    missing = sorted({p.relative_to(ROOT).parts[0].removesuffix(".py") for p in ROOT.rglob("*.py")
                      if p.name != "__init__.py" or p.parent != ROOT} - set(LAYERS) - {"__init__"})
    assert not missing, f"areas of roboseek_ms without a layer in DESIGN.md's order: {missing}"


def test_no_import_cycle():
    mods, graph, _ = _imports()

    def reach(a, b, seen):
        for x in graph.get(a, ()):
            if x == b:
                return True
            if x not in seen:
                seen.add(x)
                if reach(x, b, seen):
                    return True
        return False

    cyc = sorted(m for m in graph if m != "roboseek_ms" and reach(m, m, set()))
    assert not cyc, f"modules on an import cycle: {cyc}"


def test_the_core_never_imports_the_baselines():
    hits = [f"{p.relative_to(ROOT.parent)}:{n.lineno}" for p in ROOT.rglob("*.py") for n in ast.walk(ast.parse(p.read_text()))
            if isinstance(n, (ast.Import, ast.ImportFrom)) and any(
                (getattr(n, "module", None) or "").startswith("baselines") or a.name.startswith("baselines") for a in n.names)]
    assert not hits, f"roboseek_ms imports baselines (they plug in through entry points): {hits}"


def test_imports_of_the_package_stand_at_the_top_of_their_modules():
    """Imports hidden in functions hide the layering from readers and linters; only the CLI's
    handlers import lazily (to keep ``roboseek --help`` fast)."""
    hidden = []
    for p in ROOT.rglob("*.py"):
        if p.name in ("cli.py", "_no_prompt.py"):
            continue
        for f in ast.walk(ast.parse(p.read_text())):
            if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef)):
                hidden += [f"{p.relative_to(ROOT.parent)}:{n.lineno}" for n in ast.walk(f)
                           if isinstance(n, ast.ImportFrom) and (n.module or "").startswith("roboseek_ms.")]
    assert not hidden, f"imports of roboseek_ms inside functions: {hidden}"
