"""Grammar and library validation: every error names the file, the item and the field."""

from __future__ import annotations

import math

import numpy as np
import pytest
from grammar_files import LIBRARY, SMALL_GRAMMAR, load_text, recursive_grammar, write_files

from nlimb.grammar import GrammarError, load_grammar, load_library
from nlimb.grammar.morphology import quat_to_matrix


def replaced(text: str, old: str, new: str) -> str:
    assert text.count(old) == 1, f"test setup: {old!r} occurs {text.count(old)} times"
    return text.replace(old, new)


def expect_error(tmp_path, grammar_text, *fragments, library_text=LIBRARY, file="g.toml"):
    path = write_files(tmp_path, grammar_text, library_text)
    with pytest.raises(GrammarError) as info:
        load_grammar(path)
    message = str(info.value)
    assert str(tmp_path / file) in message, message
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"
    assert "\n" not in message
    return info.value


def test_small_grammar_is_valid(tmp_path):
    g = load_text(tmp_path, SMALL_GRAMMAR)
    assert g.name == "small" and len(g.rules) == 11


# ---- symbols ----------------------------------------------------------------------------
def test_unknown_node_symbol(tmp_path):
    text = replaced(SMALL_GRAMMAR, '{ id = "s", symbol = "SEG" }', '{ id = "s", symbol = "SEGMENT" }')
    expect_error(tmp_path, text, "rule 'short_leg'", "field 'nodes'", "unknown symbol 'SEGMENT'")


def test_unknown_edge_symbol(tmp_path):
    text = replaced(SMALL_GRAMMAR, 'symbol = "J", mount = "end"', 'symbol = "KNEE", mount = "end"')
    expect_error(tmp_path, text, "rule 'long_leg' edge 0", "field 'symbol'", "unknown symbol 'KNEE'")


def test_unknown_lhs(tmp_path):
    text = replaced(SMALL_GRAMMAR, 'name = "seg_b"\nlhs = "SEG"', 'name = "seg_b"\nlhs = "SEGG"')
    expect_error(tmp_path, text, "rule 'seg_b'", "field 'lhs'", "unknown symbol 'SEGG'")


def test_unknown_joint_in_edge_rule(tmp_path):
    text = replaced(SMALL_GRAMMAR, 'joint = "ball"', 'joint = "torso_big"')
    expect_error(tmp_path, text, "rule 'j_ball'", "field 'joint'", "'torso_big' is not a library joint")


def test_node_symbol_used_as_edge(tmp_path):
    text = replaced(SMALL_GRAMMAR, 'symbol = "J", mount = "end"', 'symbol = "SEG", mount = "end"')
    expect_error(tmp_path, text, "rule 'long_leg' edge 0", "field 'symbol'", "cannot be an edge")


def test_rule_for_a_terminal(tmp_path):
    text = SMALL_GRAMMAR + '\n[[rule]]\nname = "grow_limb"\nlhs = "limb_a"\nnodes = [{ id = "p", symbol = "limb_b" }]\n'
    expect_error(tmp_path, text, "rule 'grow_limb'", "field 'lhs'", "'limb_a' is a terminal")


def test_nonterminal_without_rule(tmp_path):
    text = replaced(SMALL_GRAMMAR, 'nodes = ["START", "TORSO", "LEG", "SEG"]', 'nodes = ["START", "TORSO", "LEG", "SEG", "TAIL"]')
    text = replaced(text, '{ id = "r", symbol = "TORSO" }, { id = "l"', '{ id = "r", symbol = "TAIL" }, { id = "l"')
    expect_error(tmp_path, text, "[symbols]", "field 'nodes'", "nonterminal 'TAIL' has no rule")


def test_unreachable_symbol(tmp_path):
    text = replaced(SMALL_GRAMMAR, 'edges = ["J"]', 'edges = ["J", "SPARE"]')
    text += '\n[[rule]]\nname = "spare_joint"\nlhs = "SPARE"\njoint = "hinge_y"\n'
    expect_error(tmp_path, text, "[symbols]", "field 'edges'", "'SPARE' cannot be reached from the start")


def test_no_finite_derivation(tmp_path):
    # Every LEG rule contains another LEG: no derivation ever ends.
    text = replaced(SMALL_GRAMMAR, '{ id = "s", symbol = "SEG" }]', '{ id = "s", symbol = "SEG" }, { id = "t", symbol = "LEG" }]\nroot = "s"\nedges = [{ parent = "s", child = "t", symbol = "J", mount = "end" }]')
    text = replaced(text, '{ id = "lower", symbol = "SEG" }', '{ id = "lower", symbol = "LEG" }')
    # START is stuck only because LEG is: both are named.
    expect_error(tmp_path, text, "[symbols]", "field 'nodes'", "no finite derivation for 'START', 'LEG'")


def test_symbol_declared_twice(tmp_path):
    text = replaced(SMALL_GRAMMAR, 'edges = ["J"]', 'edges = ["J", "SEG"]')
    expect_error(tmp_path, text, "[symbols]", "field 'edges'", "'SEG' is declared twice")


def test_nonterminal_named_like_a_part(tmp_path):
    text = replaced(SMALL_GRAMMAR, 'edges = ["J"]', 'edges = ["J", "limb_a"]')
    expect_error(tmp_path, text, "[symbols]", "field 'edges'", "'limb_a' is also a library part")


def test_duplicate_rule_name(tmp_path):
    text = replaced(SMALL_GRAMMAR, 'name = "seg_b"', 'name = "seg_a"')
    expect_error(tmp_path, text, "rule 'seg_a'", "field 'name'", "duplicate rule name")


def test_unknown_field_in_rule(tmp_path):
    text = replaced(SMALL_GRAMMAR, 'name = "j_ball"\nlhs = "J"', 'name = "j_ball"\nlhs = "J"\nweight = 2')
    expect_error(tmp_path, text, "rule 'j_ball'", "unknown field(s) weight")


def test_unknown_start_symbol(tmp_path):
    text = replaced(SMALL_GRAMMAR, 'start = "START"', 'start = "BEGIN"')
    expect_error(tmp_path, text, "[grammar]", "field 'start'", "unknown start symbol 'BEGIN'")


def test_grammar_without_rules(tmp_path):
    text = SMALL_GRAMMAR.split("[[rule]]")[0]
    expect_error(tmp_path, text, "field 'rule'", "no rules")


# ---- tree fragments ---------------------------------------------------------------------
LONG_LEG_EDGES = 'edges = [{ parent = "upper", child = "lower", symbol = "J", mount = "end" }]'


def long_leg_with(edges: str, extra_node: str = "") -> str:
    text = replaced(SMALL_GRAMMAR, LONG_LEG_EDGES, edges)
    if extra_node:
        text = replaced(text, '{ id = "lower", symbol = "SEG" }]', '{ id = "lower", symbol = "SEG" }, ' + extra_node + "]")
    return text


def test_fragment_edge_into_root(tmp_path):
    text = long_leg_with('edges = [{ parent = "lower", child = "upper", symbol = "J", mount = "end" }]')
    expect_error(tmp_path, text, "rule 'long_leg'", "field 'edges'", "points into the root 'upper'")


def test_fragment_node_with_two_parents(tmp_path):
    text = long_leg_with(
        'edges = [{ parent = "upper", child = "lower", symbol = "J", mount = "end" }, '
        '{ parent = "extra", child = "lower", symbol = "J", mount = "end" }, '
        '{ parent = "upper", child = "extra", symbol = "J", mount = "end" }]',
        '{ id = "extra", symbol = "SEG" }',
    )
    expect_error(tmp_path, text, "rule 'long_leg'", "field 'edges'", "'lower' has two parent edges")


def test_fragment_cycle_away_from_root(tmp_path):
    text = long_leg_with(
        'edges = [{ parent = "lower", child = "extra", symbol = "J", mount = "end" }, '
        '{ parent = "extra", child = "lower", symbol = "J", mount = "end" }]',
        '{ id = "extra", symbol = "SEG" }',
    )
    expect_error(tmp_path, text, "rule 'long_leg'", "field 'edges'", "form a cycle")


def test_fragment_disconnected_node(tmp_path):
    text = long_leg_with(LONG_LEG_EDGES, '{ id = "loose", symbol = "SEG" }')
    expect_error(tmp_path, text, "rule 'long_leg'", "field 'edges'", "'loose' is not connected to the root 'upper'")


def test_fragment_edge_to_unknown_node(tmp_path):
    text = long_leg_with('edges = [{ parent = "upper", child = "foot", symbol = "J", mount = "end" }]')
    expect_error(tmp_path, text, "rule 'long_leg' edge 0", "field 'child'", "'foot' is not one of the nodes")


def test_fragment_root_not_a_node(tmp_path):
    text = replaced(SMALL_GRAMMAR, 'root = "upper"', 'root = "hip"')
    expect_error(tmp_path, text, "rule 'long_leg'", "field 'root'", "root 'hip' is not one of the nodes")


def test_fragment_duplicate_node_id(tmp_path):
    text = replaced(SMALL_GRAMMAR, '{ id = "lower", symbol = "SEG" }', '{ id = "upper", symbol = "SEG" }')
    expect_error(tmp_path, text, "rule 'long_leg'", "field 'nodes'", "duplicate node id(s) upper")


@pytest.mark.parametrize("bad_id", ["up/per", "up>per", ""])
def test_fragment_node_id_with_path_separator(tmp_path, bad_id):
    # '/' and '>' build element paths; an id holding them could make two elements share a path.
    text = replaced(SMALL_GRAMMAR, '{ id = "lower", symbol = "SEG" }', f'{{ id = "{bad_id}", symbol = "SEG" }}')
    text = replaced(text, 'child = "lower", symbol = "J", mount = "end"', f'child = "{bad_id}", symbol = "J", mount = "end"')
    expect_error(tmp_path, text, "rule 'long_leg'", "field 'id'")


# ---- mounts -----------------------------------------------------------------------------
def test_edge_uses_missing_mount(tmp_path):
    text = replaced(SMALL_GRAMMAR, 'symbol = "J", mount = "end"', 'symbol = "J", mount = "ankle"')
    expect_error(tmp_path, text, "rule 'long_leg'", "field 'mount'", "mount 'ankle'", "part 'limb_a'", "its mounts: end")


def test_mount_missing_on_one_of_the_possible_parts(tmp_path):
    # TORSO can become torso_big or torso_small; only torso_big keeps the 'rear' mount.
    library = replaced(LIBRARY, "mounts = { rear = { pos = [-0.3, 0, 0] }, ", "mounts = { ")
    expect_error(tmp_path, SMALL_GRAMMAR, "rule 'double'", "field 'mount'", "part 'torso_small'", library_text=library)


def test_mirror_edge_at_a_mount_on_the_mirror_plane(tmp_path):
    # torso_small's side mount moved onto y = 0: the mirrored leg and its copy would coincide
    library = replaced(LIBRARY, "side = { pos = [-0.15, 0.1, 0]", "side = { pos = [-0.15, 0, 0]")
    expect_error(tmp_path, SMALL_GRAMMAR, "rule 'single'", "field 'mirror'", "edge t>l", "mount 'side' of part 'torso_small'",
                 "mirror plane", library_text=library)


@pytest.mark.parametrize(
    "mount, field, message",
    [
        ("{ pos = [-0.4, 0] }", "pos", "list of 3 finite numbers"),
        ('{ pos = [-0.4, 0, "x"] }', "pos", "list of 3 finite numbers"),
        ("{ rpy = [0, 0, 0] }", "pos", "missing value"),
        ("{ pos = [-0.4, 0, 0], rpy = [0, 0] }", "rpy", "list of 3 finite numbers"),
        ("{ pos = [-0.4, 0, 0], quat = [0, 0, 0, 1] }", None, "unknown field(s) quat"),
        ("3", None, "must be a table"),
    ],
)
def test_bad_mount_definition(tmp_path, mount, field, message):
    library = replaced(LIBRARY, "rear = { pos = [-0.4, 0, 0] }", f"rear = {mount}")
    fragments = ["part 'torso_big' mount 'rear'", message] + ([f"field '{field}'"] if field else [])
    expect_error(tmp_path, SMALL_GRAMMAR, *fragments, library_text=library, file="parts.toml")


# ---- physical values in the library -----------------------------------------------------
@pytest.mark.parametrize(
    "old, new, where, field, message",
    [
        ("radius = 0.03 }]\nmounts = { end = { pos = [0, 0, -0.15]", "radius = 0.0 }]\nmounts = { end = { pos = [0, 0, -0.15]",
         "part 'limb_b' geom 0", "radius", "must be positive"),
        ("radius = 0.03 }]\nmounts = { end = { pos = [0, 0, -0.15]", "radius = -0.03 }]\nmounts = { end = { pos = [0, 0, -0.15]",
         "part 'limb_b' geom 0", "radius", "must be positive"),
        ("to = [0, 0, -0.15]", "to = [0, 0, 0]", "part 'limb_b' geom 0", "to", "length must be positive"),
        ("density = 800.0\ngeoms = [{ from = [0, 0, 0], to = [0, 0, -0.15]", "density = 0\ngeoms = [{ from = [0, 0, 0], to = [0, 0, -0.15]",
         "part 'limb_b'", "density", "must be positive"),
        ("density = 800.0\nfriction = 0.9", "density = -1.0\nfriction = 0.9", "part 'limb_a'", "density", "must be positive"),
        ("friction = 0.9", "friction = -0.1", "part 'limb_a'", "friction", "must not be negative"),
        ("gear = 20.0", "gear = 0.0", "joint 'ball'", "gear", "must be positive"),
        ("gear = 10.0", "gear = -5", "joint 'hinge_y'", "gear", "must be positive"),
        ("limits = [-45, 30]", "limits = [45, 30]", "joint 'hinge_z' hinge 0", "limits", "lower limit 45.0 is above the upper limit 30.0"),
        ("limits = [-45, 30]", "limits = [-45]", "joint 'hinge_z' hinge 0", "limits", "list of 2 finite numbers"),
        ("axis = [0, 0, 1], limits = [-45, 30]", "axis = [0, 0, 0], limits = [-45, 30]", "joint 'hinge_z' hinge 0", "axis", "must not be zero"),
        ("damping = 1.0", "damping = -1.0", "joint 'hinge_y'", "damping", "must not be negative"),
        ("stiffness = 2.0", "stiffness = inf", "joint 'hinge_y'", "stiffness", "finite number"),
        ("gear = 10.0", 'gear = "10"', "joint 'hinge_y'", "gear", "finite number"),
        ('class = "small"\nhinges = [{ axis = [0, 1, 0]', 'class = "large"\nhinges = [{ axis = [0, 1, 0]',
         "joint 'hinge_y'", "class", "unknown joint class 'large'"),
    ],
)
def test_bad_physical_value(tmp_path, old, new, where, field, message):
    library = replaced(LIBRARY, old, new)
    expect_error(tmp_path, SMALL_GRAMMAR, where, f"field '{field}'", message, library_text=library, file="parts.toml")


def test_part_without_geoms(tmp_path):
    library = replaced(LIBRARY, "geoms = [{ from = [0, 0, 0], to = [0, 0, -0.15], radius = 0.03 }]", "geoms = []")
    expect_error(tmp_path, SMALL_GRAMMAR, "part 'limb_b'", "field 'geoms'", library_text=library, file="parts.toml")


def test_library_name_clash(tmp_path):
    library = LIBRARY + '\n[joint.limb_a]\nclass = "small"\nhinges = [{ axis = [1, 0, 0], limits = [0, 1] }]\n'
    expect_error(tmp_path, SMALL_GRAMMAR, "both a part and a joint: limb_a", library_text=library, file="parts.toml")


def test_library_loads_in_si_units(tmp_path):
    (tmp_path / "parts.toml").write_text(LIBRARY)
    lib = load_library(tmp_path / "parts.toml")
    hinge = lib.joints["hinge_z"].hinges[0]
    assert (hinge.lower, hinge.upper) == pytest.approx((math.radians(-45), math.radians(30)))
    assert lib.joints["ball"].gear == 20.0  # the joint's own value overrides its class
    assert lib.joints["hinge_y"].velocity_limit == pytest.approx(2 * math.pi)  # default 360 deg/s
    assert lib.parts["limb_b"].friction == 1.0  # default


def test_mount_rpy_is_yaw_pitch_roll(tmp_path):
    (tmp_path / "parts.toml").write_text(LIBRARY)
    quat = load_library(tmp_path / "parts.toml").parts["torso_big"].mounts["side"].quat  # rpy = [10, 0, 20]
    roll, yaw = math.radians(10), math.radians(20)
    rx = np.array([[1, 0, 0], [0, math.cos(roll), -math.sin(roll)], [0, math.sin(roll), math.cos(roll)]])
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    assert quat_to_matrix(quat) == pytest.approx(rz @ rx)


# ---- files ------------------------------------------------------------------------------
def test_malformed_grammar_toml(tmp_path):
    expect_error(tmp_path, SMALL_GRAMMAR.replace('name = "small"', 'name = "small'), "not valid TOML")


def test_malformed_library_toml(tmp_path):
    expect_error(tmp_path, SMALL_GRAMMAR, "not valid TOML", library_text=LIBRARY + "\n[part.broken\n", file="parts.toml")


def test_missing_library_file(tmp_path):
    text = replaced(SMALL_GRAMMAR, 'library = "parts.toml"', 'library = "no_such_parts.toml"')
    expect_error(tmp_path, text, "[grammar]", "field 'library'", "'no_such_parts.toml' not found")


def test_missing_grammar_file(tmp_path):
    with pytest.raises(GrammarError, match="file not found") as info:
        load_grammar(tmp_path / "absent.toml")
    assert str(tmp_path / "absent.toml") in str(info.value)


def test_unknown_builtin_grammar_name():
    with pytest.raises(GrammarError, match=r"no grammar named 'octopod' \(built in: hexapod"):
        load_grammar("octopod")


def test_directory_instead_of_grammar(tmp_path):
    with pytest.raises(GrammarError, match="cannot read"):
        load_grammar(tmp_path)


# ---- depth limits -----------------------------------------------------------------------
@pytest.mark.parametrize("value", ["0", "-2", '"3"', "true", "2.5", "1025", "99999999"])
def test_bad_max_depth(tmp_path, value):
    # Past 1024 levels a design outgrows the 1024 elements a sampled one may have (and counting
    # a chain 10**8 levels deep ran for hours).
    text = recursive_grammar().replace('start = "CHAIN"', f'start = "CHAIN"\nmax_depth = {value}')
    expect_error(tmp_path, text, "[grammar]", "field 'max_depth'", "must be an integer from 1 to 1024")


def test_max_depth_too_small_for_any_design(tmp_path):
    # SMALL_GRAMMAR needs 4 levels (START, LEG, SEG/J ...); with 2 there is no complete design.
    text = replaced(SMALL_GRAMMAR, 'start = "START"', 'start = "START"\nmax_depth = 2')
    expect_error(tmp_path, text, "[grammar]", "field 'max_depth'", "no design fits")


def test_recursive_grammar_without_depth_loads(tmp_path):
    g = load_text(tmp_path, recursive_grammar())
    assert g.recursive and g.max_depth is None and g.count() == math.inf
    with pytest.raises(GrammarError, match="max_depth"):
        g.max_sizes
    with pytest.raises(GrammarError, match="max_depth"):
        g.sample(seed=0, mode="uniform")
    with pytest.raises(GrammarError, match="max_depth"):
        next(g.enumerate())


def test_unknown_sampling_mode():
    with pytest.raises(ValueError, match="unknown sampling mode 'designs'"):
        load_grammar("hexapod").sample(seed=0, mode="designs")
