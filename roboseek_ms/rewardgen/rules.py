"""The first check of generated reward code: parse it, then walk its AST against an allow-list.

Allowed: top-level functions (one of them ``reward(s)``) and constant assignments; inside them
arithmetic, comparisons, ``if``, assignments, calls to the allowed ``torch`` and ``math``
functions, tensor methods and the reward state's quantities (:mod:`roboseek_ms.rewardgen.runtime`),
``for`` over a constant, bounded ``range``. Refused, each with its rule's name and line: imports,
names and attributes starting with ``_``, ``exec``/``eval``/``open``/``getattr`` and the other
builtins that reach outside, ``while`` and loops over anything but a bounded range, constants big
enough to allocate gigabytes, any other statement (``class``, ``with``, ``try``, ``lambda``, ...).
A whitelist rather than a blacklist, the way RestrictedPython and simpleeval keep evaluated code in
its box; the sandbox's process limits (:mod:`roboseek_ms.rewardgen.sandbox`) are the second wall.
"""

from __future__ import annotations

import ast

from roboseek_ms.rewardgen.runtime import (
    BUILTINS,
    ENTRY,
    MATH_NAMES,
    STATE_ATTRIBUTES,
    TENSOR_ATTRIBUTES,
    TORCH_FUNCTIONS,
    TORCH_NAMESPACES,
)

MAX_LOOP = 1000
"""Iterations a ``for`` over ``range`` may make."""
MAX_CONSTANT = 10 ** 6
"""The largest integer a program may write or compute from constants (a reward needs no tensor of
a million elements; ``torch.zeros(10**10 // 4)`` is 10 GB)."""
FORBIDDEN_NAMES = frozenset("""
exec eval open getattr setattr delattr hasattr compile globals locals vars input breakpoint type object super dir
help memoryview classmethod staticmethod property exit quit print id iter next map filter reload import
""".split())

_NODES = (ast.Module, ast.FunctionDef, ast.arguments, ast.arg, ast.Return, ast.Assign, ast.AugAssign, ast.AnnAssign,
          ast.Expr, ast.If, ast.IfExp, ast.For, ast.comprehension, ast.ListComp, ast.GeneratorExp, ast.Tuple, ast.List,
          ast.Constant, ast.Name, ast.Load, ast.Store, ast.Attribute, ast.Subscript, ast.Slice, ast.Call, ast.keyword,
          ast.BinOp, ast.UnaryOp, ast.BoolOp, ast.Compare, ast.Pass, ast.operator, ast.unaryop, ast.boolop, ast.cmpop,
          ast.expr_context)
_NODE_RULES = {ast.Import: "no-import", ast.ImportFrom: "no-import", ast.While: "unbounded-loop",
               ast.Lambda: "no-lambda", ast.ClassDef: "no-class", ast.AsyncFunctionDef: "no-async",
               ast.Global: "no-global", ast.Nonlocal: "no-global", ast.With: "no-with", ast.Try: "no-try",
               ast.Delete: "no-delete", ast.Yield: "no-yield", ast.YieldFrom: "no-yield", ast.Await: "no-async"}


class RewardRejected(ValueError):
    """Generated code refused by a validation rule: ``rule``, ``line`` (None where the rule is about
    the whole result) and what was wrong."""

    def __init__(self, rule: str, message: str, line: int | None = None, where: str = "reward code"):
        self.rule, self.line, self.detail = rule, line, message
        at = f"{where}, line {line}" if line else where
        super().__init__(f"{at}: rule '{rule}': {message}")


def _const_int(node) -> int | float | None:
    """The value of a constant integer expression (literals and arithmetic on them), or None."""
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) and not isinstance(node.value, bool):
        return node.value
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        v = _const_int(node.operand)
        return None if v is None else (-v if isinstance(node.op, ast.USub) else v)
    if isinstance(node, ast.BinOp):
        a, b = _const_int(node.left), _const_int(node.right)
        if a is None or b is None:
            return None
        if isinstance(node.op, ast.Pow):
            if abs(b) > 64 or abs(a) > MAX_CONSTANT:
                return float("inf")  # too big to fold: the size rule refuses it
            try:
                v = a ** b
            except (OverflowError, ZeroDivisionError):
                return float("inf")
            return v if isinstance(v, (int, float)) else None
        ops = {ast.Add: lambda: a + b, ast.Sub: lambda: a - b, ast.Mult: lambda: a * b,
               ast.FloorDiv: lambda: a // b if b else None, ast.Div: lambda: a / b if b else None,
               ast.Mod: lambda: a % b if b else None}
        f = ops.get(type(node.op))
        return f() if f else None
    return None


def _assigned_names(tree) -> set[str]:
    names = set()
    for n in ast.walk(tree):
        if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store):
            names.add(n.id)
        elif isinstance(n, ast.arg):
            names.add(n.arg)
        elif isinstance(n, ast.FunctionDef):
            names.add(n.name)
    return names


def _check_range(call: ast.Call) -> None:
    if not (isinstance(call.func, ast.Name) and call.func.id == "range"):
        return
    vals = [_const_int(a) for a in call.args]
    if call.keywords or not 1 <= len(vals) <= 3 or any(v is None or not float(v).is_integer() for v in vals):
        raise RewardRejected("unbounded-loop", "range() takes constant integers only", call.lineno)
    if len(range(*map(int, vals))) > MAX_LOOP:
        raise RewardRejected("unbounded-loop", f"range of more than {MAX_LOOP} iterations", call.lineno)


def _check_attribute(node: ast.Attribute, state_arg, state_names, reject) -> None:
    if node.attr.startswith("_"):
        reject("private-attribute", f"attribute {node.attr!r} starts with '_'", node)
    v = node.value
    if isinstance(v, ast.Name) and v.id == "torch":
        if node.attr not in TORCH_FUNCTIONS and node.attr not in TORCH_NAMESPACES:
            reject("torch-function", f"torch.{node.attr} is not among the allowed torch functions", node)
    elif isinstance(v, ast.Attribute) and isinstance(v.value, ast.Name) and v.value.id == "torch":
        if node.attr not in TORCH_NAMESPACES.get(v.attr, ()):
            reject("torch-function", f"torch.{v.attr}.{node.attr} is not allowed", node)
    elif isinstance(v, ast.Name) and v.id == "math":
        if node.attr not in MATH_NAMES:
            reject("math-function", f"math.{node.attr} is not among the allowed math functions", node)
    elif isinstance(v, ast.Name) and v.id == state_arg:
        if node.attr not in state_names:
            reject("unknown-quantity", f"the reward state has no {node.attr!r}; valid: {sorted(state_names)}", node)
    elif node.attr not in TENSOR_ATTRIBUTES:
        reject("attribute-not-allowed", f"attribute {node.attr!r} is not an allowed tensor method", node)


def check_program(code: str, quantities, where: str = "reward code") -> ast.Module:
    """Parse ``code`` and check it (module docstring) for a reward over ``quantities``;
    raises :class:`RewardRejected` naming the rule and the line."""
    try:
        tree = ast.parse(code, filename="<reward>")
    except SyntaxError as e:
        raise RewardRejected("syntax", f"{e.msg}", e.lineno, where) from None
    state_names = {q.name for q in quantities} | STATE_ATTRIBUTES
    known = _assigned_names(tree) | set(BUILTINS) | {"torch", "math"}

    def reject(rule, message, node):
        raise RewardRejected(rule, message, getattr(node, "lineno", None), where)

    entries = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == ENTRY]
    if len(entries) != 1:
        reject("entry", f"define one top-level function {ENTRY}(s), found {len(entries)}", tree.body[0] if tree.body else None)
    for top in tree.body:
        if isinstance(top, ast.FunctionDef):
            continue
        if isinstance(top, ast.Expr) and isinstance(top.value, ast.Constant) and isinstance(top.value.value, str):
            continue  # a docstring
        if isinstance(top, (ast.Assign, ast.AnnAssign)) and all(isinstance(n, (ast.Constant, ast.Name, ast.Store,
                                                                              ast.Tuple, ast.Load, ast.BinOp,
                                                                              ast.UnaryOp, ast.operator, ast.unaryop))
                                                                 for n in ast.walk(top)):
            continue
        if type(top) in _NODE_RULES:
            break  # the walk below names its rule
        reject("top-level", f"at the top level only functions and constants are allowed, not {type(top).__name__}",
               top)
    for f in tree.body:
        if isinstance(f, ast.FunctionDef):
            if f.decorator_list:
                reject("no-decorator", "functions take no decorators", f)
            if any(isinstance(n, ast.FunctionDef) for n in ast.walk(f) if n is not f):
                reject("nested-function", "define functions at the top level only", f)
            a = f.args
            if a.vararg or a.kwarg or a.kwonlyargs or a.defaults or a.kw_defaults:
                reject("arguments", "functions take plain positional arguments only", f)
    state_arg = entries[0].args.args[0].arg if entries[0].args.args else None
    if len(entries[0].args.args) != 1:
        reject("entry", f"{ENTRY}() takes one argument, the reward state", entries[0])

    nodes = sorted(ast.walk(tree), key=lambda n: (getattr(n, "lineno", 0), getattr(n, "col_offset", 0)))
    for node in nodes:  # what the program is made of, then the names it reaches, then the rest
        t = type(node)
        if t in _NODE_RULES:
            what = "imports" if _NODE_RULES[t] == "no-import" else f"{t.__name__} statements"
            reject(_NODE_RULES[t], f"{what} are not allowed", node)
        if not isinstance(node, _NODES):
            reject("node-not-allowed", f"{t.__name__} is not allowed in a reward", node)
        if isinstance(node, ast.Constant) and isinstance(node.value, (bytes, complex)):
            reject("node-not-allowed", f"{type(node.value).__name__} constants are not allowed", node)
    for node in nodes:
        if isinstance(node, ast.Name):
            if node.id.startswith("_"):
                reject("private-name", f"name {node.id!r} starts with '_'", node)
            if node.id in FORBIDDEN_NAMES:
                reject("forbidden-name", f"{node.id!r} is not allowed", node)
            if isinstance(node.ctx, ast.Load) and node.id not in known:
                reject("unknown-name", f"{node.id!r} is neither assigned nor one of {sorted(BUILTINS)}, torch, math",
                       node)
        elif isinstance(node, ast.arg) and node.arg.startswith("_"):
            reject("private-name", f"argument {node.arg!r} starts with '_'", node)
    for node in nodes:
        if isinstance(node, ast.Attribute):
            _check_attribute(node, state_arg, state_names, reject)
        elif isinstance(node, ast.For):
            if not isinstance(node.iter, ast.Call) or not (isinstance(node.iter.func, ast.Name)
                                                          and node.iter.func.id == "range"):
                reject("unbounded-loop", "for loops go over a constant range() only", node)
        elif isinstance(node, ast.comprehension):
            if not isinstance(node.iter, ast.Call) or not (isinstance(node.iter.func, ast.Name)
                                                          and node.iter.func.id == "range"):
                reject("unbounded-loop", "comprehensions go over a constant range() only", node.iter)
        elif isinstance(node, ast.Call):
            _check_range(node)
        if isinstance(node, (ast.Constant, ast.BinOp, ast.UnaryOp)):
            v = _const_int(node)
            if v is not None and abs(v) > MAX_CONSTANT:
                reject("size-limit", f"a constant of {v:.3g} > {MAX_CONSTANT} (a reward needs no tensors that large)",
                       node)
    return tree


TENSOR_CONSTRUCTORS = frozenset({"zeros", "ones", "full", "tensor", "as_tensor", "arange", "linspace", "eye"})


def builds_tensors(tree: ast.Module) -> bool:
    """Whether the program makes tensors of its own (``torch.zeros(...)``, ``x.to(...)``), which
    may land off the states' device; the others only compute on the states' tensors."""
    for n in ast.walk(tree):
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute):
            f = n.func
            if f.attr == "to" or (isinstance(f.value, ast.Name) and f.value.id == "torch"
                                  and f.attr in TENSOR_CONSTRUCTORS):
                return True
    return False
