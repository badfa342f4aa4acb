"""The kernel convention of kernels/, checked on the source (after mujoco_warp's kernel analyzer):

- every ``@wp.kernel`` groups its arguments under ``# Model:``, ``# State in:`` and ``# State out:``
  (in that order, each at most once, every argument under one); State-in names end in ``_in``,
  State-out names in ``_out`` or ``_inout``, and Model names in neither;
- one thread-id order: ``e = wp.tid()`` over envs (or items), ``slot, e = wp.tid()`` in 2-D, the
  env (or item) last;
- every kernel module sets ``enable_backward`` False (no gradient is ever taken, and the adjoint
  code is most of a cold compile);
- no module imports another's private (``_``) names, and every kernel is launched somewhere.
"""

from __future__ import annotations

import ast
import re
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
KERNELS = sorted(p for p in (ROOT / "kernels").glob("*.py") if p.name != "__init__.py")
LABELS = ("Model:", "State in:", "State out:")
LAUNCH_SITES = [ROOT / d for d in ("engine", "kernels", "learn", "tools", "nlimb")]


def is_kernel(node) -> bool:
    return isinstance(node, ast.FunctionDef) and any(
        (isinstance(d, ast.Attribute) and d.attr == "kernel") or (isinstance(d, ast.Name) and d.id == "kernel")
        for d in node.decorator_list)


def kernels(path: Path):
    return [n for n in ast.parse(path.read_text()).body if is_kernel(n)]


def comments(path: Path) -> dict[int, str]:
    with open(path, "rb") as f:
        return {t.start[0]: t.string.lstrip("#").strip() for t in tokenize.tokenize(f.readline) if t.type == tokenize.COMMENT}


def argument_groups(path: Path, fn: ast.FunctionDef) -> dict[str, str | None]:
    """Each argument's group label (the last label comment above it inside the signature)."""
    notes = comments(path)
    groups, label = {}, None
    last = fn.args.args[-1].lineno if fn.args.args else fn.lineno
    order = []
    for line in range(fn.lineno, last + 1):
        if line in notes:
            assert notes[line] in LABELS, f"{path.name}:{line} {fn.name}: label {notes[line]!r} is not one of {LABELS}"
            label = notes[line]
            order.append(label)
        for a in fn.args.args:
            if a.lineno == line:
                groups[a.arg] = label
    assert order == sorted(order, key=LABELS.index) and len(set(order)) == len(order), f"{fn.name}: labels {order}"
    return groups


def all_kernels():
    return [(p, fn) for p in KERNELS for fn in kernels(p)]


@pytest.mark.parametrize("path,fn", all_kernels(), ids=lambda x: getattr(x, "name", None))
def test_argument_groups_and_suffixes(path, fn):
    for name, label in argument_groups(path, fn).items():
        assert label is not None, f"{fn.name}: argument {name} has no group label"
        if label == "State in:":
            assert name.endswith("_in"), f"{fn.name}: state input {name} must end in _in"
        elif label == "State out:":
            assert name.endswith(("_out", "_inout")), f"{fn.name}: state output {name} must end in _out or _inout"
        else:
            assert not name.endswith(("_in", "_out", "_inout")), f"{fn.name}: model argument {name} has a state suffix"


@pytest.mark.parametrize("path,fn", all_kernels(), ids=lambda x: getattr(x, "name", None))
def test_thread_id_order(path, fn):
    tids = [n for n in ast.walk(fn) if isinstance(n, ast.Assign) and isinstance(n.value, ast.Call)
            and isinstance(n.value.func, ast.Attribute) and n.value.func.attr == "tid"]
    assert len(tids) <= 1, f"{fn.name}: one wp.tid() call"
    if not tids:  # a single-thread kernel
        return
    target = tids[0].targets[0]
    names = [t.id for t in target.elts] if isinstance(target, ast.Tuple) else [target.id]
    assert names[-1] == "e", f"{fn.name}: the env (item) index comes last and is named e, got {names}"


@pytest.mark.parametrize("path", KERNELS, ids=lambda p: p.name)
def test_backward_disabled(path):
    text = path.read_text()
    if not kernels(path):
        return
    assert re.search(r'wp\.set_module_options\(\{"enable_backward": False\}\)', text), path.name


def test_no_private_imports_across_modules():
    for path in [p for d in LAUNCH_SITES + [ROOT / "tests"] for p in d.rglob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and "kernels" in (node.module or "") or (
                    isinstance(node, ast.ImportFrom) and path.parent.name == "kernels" and node.level):
                private = [a.name for a in node.names if a.name.startswith("_")]
                assert not private, f"{path.relative_to(ROOT)} imports private {private} from {node.module}"


def test_every_kernel_is_launched():
    """Each kernel is named on some line that launches it or picks it for a launch."""
    lines = [line for d in LAUNCH_SITES for p in d.rglob("*.py") for line in p.read_text().splitlines()
             if not line.lstrip().startswith(("def ", "from ", "import ", "wp.overload", "#"))]
    for path, fn in all_kernels():
        used = [line for line in lines if re.search(r"\b%s\b" % fn.name, line) and any(w in line for w in ("launch", "kernel", "dim="))]
        assert used, f"{path.name}: kernel {fn.name} is never launched"
