"""Small part libraries and grammars written into tmp_path, shared by the grammar tests."""

from __future__ import annotations

from pathlib import Path

from nlimb.grammar import load_grammar

LIBRARY = """
[library]
name = "test-parts"

[joint_class.small]
damping = 1.0
armature = 0.01
stiffness = 2.0
gear = 10.0

[joint.hinge_y]
class = "small"
hinges = [{ axis = [0, 1, 0], limits = [-90, 90] }]

[joint.hinge_z]
class = "small"
hinges = [{ axis = [0, 0, 1], limits = [-45, 30] }]

[joint.ball]
class = "small"
gear = 20.0
hinges = [
    { axis = [1, 0, 0], limits = [-30, 30] },
    { axis = [0, 1, 0], limits = [-60, 60] },
    { axis = [0, 0, 1], limits = [-60, 60] },
]

[part.torso_big]
density = 1000.0
geoms = [{ from = [0, 0, 0], to = [-0.4, 0, 0], radius = 0.05 }]
mounts = { rear = { pos = [-0.4, 0, 0] }, side = { pos = [-0.2, 0.1, 0], rpy = [10, 0, 20] } }

[part.torso_small]
density = 1000.0
geoms = [{ from = [0, 0, 0], to = [-0.3, 0, 0], radius = 0.05 }]
mounts = { rear = { pos = [-0.3, 0, 0] }, side = { pos = [-0.15, 0.1, 0], rpy = [10, 0, 20] } }

[part.limb_a]
density = 800.0
friction = 0.9
geoms = [{ from = [0, 0, 0], to = [0.05, 0.02, -0.2], radius = 0.03 }]
mounts = { end = { pos = [0.05, 0.02, -0.2] } }

[part.limb_b]
density = 800.0
geoms = [{ from = [0, 0, 0], to = [0, 0, -0.15], radius = 0.03 }]
mounts = { end = { pos = [0, 0, -0.15] } }
"""

# Mirror edges, a terminal edge, edge rules and a two-level choice (LEG -> SEG..., SEG -> part).
# TORSO = 2, J = 3, SEG = 2, LEG = 2 + 2*3*2 = 14; single = 2*3*14 = 84, double = 2*2*3*14 = 168.
SMALL_GRAMMAR = """
[grammar]
name = "small"
library = "parts.toml"
start = "START"

[symbols]
nodes = ["START", "TORSO", "LEG", "SEG"]
edges = ["J"]

[[rule]]
name = "single"
lhs = "START"
root = "t"
nodes = [{ id = "t", symbol = "TORSO" }, { id = "l", symbol = "LEG" }]
edges = [{ parent = "t", child = "l", symbol = "J", mount = "side", mirror = true }]

[[rule]]
name = "double"
lhs = "START"
root = "t"
nodes = [{ id = "t", symbol = "TORSO" }, { id = "r", symbol = "TORSO" }, { id = "l", symbol = "LEG" }]
edges = [
    { parent = "t", child = "r", symbol = "hinge_y", mount = "rear" },
    { parent = "r", child = "l", symbol = "J", mount = "side", mirror = true },
]

[[rule]]
name = "big_torso"
lhs = "TORSO"
nodes = [{ id = "p", symbol = "torso_big" }]

[[rule]]
name = "small_torso"
lhs = "TORSO"
nodes = [{ id = "p", symbol = "torso_small" }]

[[rule]]
name = "short_leg"
lhs = "LEG"
nodes = [{ id = "s", symbol = "SEG" }]

[[rule]]
name = "long_leg"
lhs = "LEG"
root = "upper"
nodes = [{ id = "upper", symbol = "SEG" }, { id = "lower", symbol = "SEG" }]
edges = [{ parent = "upper", child = "lower", symbol = "J", mount = "end" }]

[[rule]]
name = "seg_a"
lhs = "SEG"
nodes = [{ id = "p", symbol = "limb_a" }]

[[rule]]
name = "seg_b"
lhs = "SEG"
nodes = [{ id = "p", symbol = "limb_b" }]

[[rule]]
name = "j_hinge_y"
lhs = "J"
joint = "hinge_y"

[[rule]]
name = "j_hinge_z"
lhs = "J"
joint = "hinge_z"

[[rule]]
name = "j_ball"
lhs = "J"
joint = "ball"
"""
SMALL_COUNT = 252

# START -> a bare torso (1 design) | a torso with one LEG (3 * 14 = 42 designs): choosing rules
# uniformly gives the bare torso probability 1/2, choosing designs uniformly gives it 1/43.
LOPSIDED_GRAMMAR = """
[grammar]
name = "lopsided"
library = "parts.toml"
start = "START"

[symbols]
nodes = ["START", "LEG", "SEG"]
edges = ["J"]

[[rule]]
name = "bare"
lhs = "START"
nodes = [{ id = "t", symbol = "torso_big" }]

[[rule]]
name = "legged"
lhs = "START"
root = "t"
nodes = [{ id = "t", symbol = "torso_small" }, { id = "l", symbol = "LEG" }]
edges = [{ parent = "t", child = "l", symbol = "J", mount = "side" }]

[[rule]]
name = "short_leg"
lhs = "LEG"
nodes = [{ id = "s", symbol = "SEG" }]

[[rule]]
name = "long_leg"
lhs = "LEG"
root = "upper"
nodes = [{ id = "upper", symbol = "SEG" }, { id = "lower", symbol = "SEG" }]
edges = [{ parent = "upper", child = "lower", symbol = "J", mount = "end" }]

[[rule]]
name = "seg_a"
lhs = "SEG"
nodes = [{ id = "p", symbol = "limb_a" }]

[[rule]]
name = "seg_b"
lhs = "SEG"
nodes = [{ id = "p", symbol = "limb_b" }]

[[rule]]
name = "j_hinge_y"
lhs = "J"
joint = "hinge_y"

[[rule]]
name = "j_hinge_z"
lhs = "J"
joint = "hinge_z"

[[rule]]
name = "j_ball"
lhs = "J"
joint = "ball"
"""
LOPSIDED_COUNT = 43


def recursive_grammar(max_depth: int | None = None) -> str:
    """A chain of limbs of any length: CHAIN -> limb | limb + J + CHAIN.

    With depth budget d: c(1) = 2 (the two stop rules), c(d) = 2 + 3 * c(d - 1).
    """
    depth = f"max_depth = {max_depth}" if max_depth is not None else ""
    return f"""
[grammar]
name = "chain"
library = "parts.toml"
start = "CHAIN"
{depth}

[symbols]
nodes = ["CHAIN"]
edges = ["J"]

[[rule]]
name = "stop_a"
lhs = "CHAIN"
nodes = [{{ id = "l", symbol = "limb_a" }}]

[[rule]]
name = "stop_b"
lhs = "CHAIN"
nodes = [{{ id = "l", symbol = "limb_b" }}]

[[rule]]
name = "grow"
lhs = "CHAIN"
root = "l"
nodes = [{{ id = "l", symbol = "limb_b" }}, {{ id = "c", symbol = "CHAIN" }}]
edges = [{{ parent = "l", child = "c", symbol = "J", mount = "end" }}]

[[rule]]
name = "j_hinge_y"
lhs = "J"
joint = "hinge_y"

[[rule]]
name = "j_hinge_z"
lhs = "J"
joint = "hinge_z"

[[rule]]
name = "j_ball"
lhs = "J"
joint = "ball"
"""


def chain_count(depth: int) -> int:
    n = 2
    for _ in range(depth - 1):
        n = 2 + 3 * n
    return n


def write_files(tmp_path: Path, grammar_text: str, library_text: str = LIBRARY, name: str = "g.toml") -> Path:
    """Write the grammar next to its library (parts.toml); returns the grammar's path."""
    (tmp_path / "parts.toml").write_text(library_text)
    path = tmp_path / name
    path.write_text(grammar_text)
    return path


def load_text(tmp_path: Path, grammar_text: str, library_text: str = LIBRARY):
    return load_grammar(write_files(tmp_path, grammar_text, library_text))


def start_graph_grammar() -> str:
    """SMALL_GRAMMAR's 'single' rule as a [start] graph (with a mirror edge) instead of a START symbol."""
    head, node_rules = SMALL_GRAMMAR.split('[[rule]]\nname = "big_torso"')
    head = head[: head.index("[[rule]]")].replace('start = "START"\n', "").replace('nodes = ["START", ', "nodes = [")
    start = (
        '[start]\nroot = "t"\nnodes = [{ id = "t", symbol = "TORSO" }, { id = "l", symbol = "LEG" }]\n'
        'edges = [{ parent = "t", child = "l", symbol = "J", mount = "side", mirror = true }]\n\n'
    )
    return head.replace("[symbols]", start + "[symbols]") + '[[rule]]\nname = "big_torso"' + node_rules


def one_part_rule(name: str, lhs: str, part: str) -> str:
    """A [[rule]] table: ``lhs`` becomes the single node ``part``."""
    return f'\n[[rule]]\nname = "{name}"\nlhs = "{lhs}"\nnodes = [{{ id = "n", symbol = "{part}" }}]\n'


def branching_grammar(max_depth: int | None = None) -> str:
    """TREE -> limb | limb with three TREE children: 1.5 TREEs per TREE expanded on average, so
    with no max_depth a rule-uniform derivation may never end. With depth budget d there are
    t(d) = 1 + t(d - 1)**3 designs, t(1) = 1."""
    depth = f"max_depth = {max_depth}" if max_depth is not None else ""
    head = f'[grammar]\nname = "branching"\nlibrary = "parts.toml"\nstart = "TREE"\n{depth}\n[symbols]\nnodes = ["TREE"]\n'
    children = ", ".join(f'{{ parent = "l", child = "{c}", symbol = "{j}", mount = "end" }}'
                         for c, j in (("a", "hinge_y"), ("b", "hinge_z"), ("c", "ball")))
    return head + one_part_rule("leaf", "TREE", "limb_a") + f"""
[[rule]]
name = "fork"
lhs = "TREE"
root = "l"
nodes = [{{ id = "l", symbol = "limb_b" }}, {{ id = "a", symbol = "TREE" }}, {{ id = "b", symbol = "TREE" }},
         {{ id = "c", symbol = "TREE" }}]
edges = [{children}]
"""
