"""Partial designs, canonical ids, and design files (round trips and corrupt input)."""

from __future__ import annotations

import copy
import json
from dataclasses import fields

import numpy as np
import pytest
from grammar_files import SMALL_GRAMMAR, load_text

from nlimb.grammar import Design, GrammarError, Morphology, load_grammar
from nlimb.grammar.grammar import EDGE, JOINT


@pytest.fixture(scope="module")
def hexapod():
    return load_grammar("hexapod")


@pytest.fixture
def small(tmp_path):
    return load_text(tmp_path, SMALL_GRAMMAR)


def path_of(pd, index) -> str:
    return "/".join(pd.elements()[index].path)


def rederive(grammar, design, pick) -> Design:
    """Apply the design's rules again, choosing which open nonterminal to expand next with ``pick``."""
    rule_at = dict(design.derivation)
    pd = grammar.start_design()
    while not pd.is_complete():
        index, options = pick(pd.expansions())
        rule = grammar.rule_by_name[rule_at[path_of(pd, index)]]
        assert rule.id in options
        pd.apply(index, rule.id)
    return pd.to_design()


def assert_same_morphology(a: Morphology, b: Morphology):
    for f in fields(Morphology):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), f.name
        else:
            assert x == y, f.name


# ---- partial designs --------------------------------------------------------------------
def test_start_design_tokens(hexapod):
    pd = hexapod.start_design()
    assert pd.tokens() == [hexapod.symbol_id["START"]]
    assert pd.token_parents() == [-1]
    assert pd.expansions() == [(0, [hexapod.rule_by_name["two_segments"].id, hexapod.rule_by_name["three_segments"].id])]
    assert not pd.is_complete()


def test_tokens_form_a_depth_first_tree_alternating_nodes_and_edges(hexapod):
    rng = np.random.default_rng(0)
    pd = hexapod.start_design()
    while not pd.is_complete():
        tokens, parents = pd.tokens(), pd.token_parents()
        assert len(tokens) == len(parents) == len(pd.elements())
        assert parents[0] == -1 and all(0 <= p < i for i, p in enumerate(parents) if i)
        for i, p in enumerate(parents[1:], 1):
            # An edge's parent is a node and a node's parent is an edge.
            is_edge = hexapod.kind(hexapod.symbols[tokens[i]]) in (EDGE, JOINT)
            assert is_edge != (hexapod.kind(hexapod.symbols[tokens[p]]) in (EDGE, JOINT))
        expansions = pd.expansions()
        for index, options in expansions:
            symbol = hexapod.symbols[tokens[index]]
            assert not hexapod.is_terminal(symbol)
            assert options == [r.id for r in hexapod.rules_for(symbol)]
        assert len(expansions) == sum(not hexapod.is_terminal(hexapod.symbols[t]) for t in tokens)
        index, options = expansions[rng.integers(len(expansions))]
        pd.apply(index, options[rng.integers(len(options))])
    assert pd.expansions() == []


def test_apply_rejects_bad_moves(hexapod):
    pd = hexapod.start_design()
    with pytest.raises(GrammarError, match="rule 'big_body' expands 'BODY_PART', not 'START'"):
        pd.apply(0, hexapod.rule_by_name["big_body"].id)
    with pytest.raises(IndexError, match="token index 1 out of range"):
        pd.apply(1, 0)
    with pytest.raises(IndexError, match="rule id 99 out of range"):
        pd.apply(0, 99)
    with pytest.raises(GrammarError, match="not complete: nonterminals START remain"):
        pd.to_design()
    with pytest.raises(GrammarError, match="unknown rule 'jump'"):
        pd.apply_path("START", "jump")
    with pytest.raises(GrammarError, match="no nonterminal at path 'START/front'"):
        pd.apply_path("START/front", "big_body")


def test_copy_is_independent(hexapod):
    pd = hexapod.start_design().apply(0, hexapod.rule_by_name["two_segments"].id)
    before = pd.tokens()
    other = pd.copy()
    other.apply(*[(i, opts[0]) for i, opts in other.expansions()][0])
    assert pd.tokens() == before and other.tokens() != before
    assert len(pd.derivation) == 1 and len(other.derivation) == 2


# ---- canonical ids ----------------------------------------------------------------------
def test_ids_are_stable(hexapod):
    """Design files, checkpoints and USD exports name designs by id: it must not drift between
    versions (these are the ids before the digests were memoised)."""
    assert [hexapod.sample(seed=s).id for s in (0, 1, 2)] == ["2c2fb72d877ca39e", "f0456f81fb368b2d", "8bc3fbceb2465d66"]


ORDERS = {
    "first": lambda exps: exps[0],
    "last": lambda exps: exps[-1],
    "middle": lambda exps: exps[len(exps) // 2],
}


@pytest.mark.parametrize("grammar_name", ["hexapod", "small"])
def test_derivation_order_does_not_change_the_design(hexapod, small, grammar_name):
    g = hexapod if grammar_name == "hexapod" else small
    for seed in range(15):
        design = g.sample(seed=seed)
        for pick in ORDERS.values():
            again = rederive(g, design, pick)
            assert again.id == design.id
            assert again.to_json() == design.to_json()
            assert_same_morphology(again.morphology, design.morphology)


def test_random_derivation_orders_agree(hexapod):
    rng = np.random.default_rng(5)
    design = hexapod.sample(seed=11, mode="uniform")
    jsons = {rederive(hexapod, design, lambda exps: exps[rng.integers(len(exps))]).to_json() for _ in range(10)}
    assert jsons == {design.to_json()}


def test_child_order_in_the_rule_does_not_change_the_id(tmp_path):
    edges = [
        '{ parent = "t", child = "a", symbol = "hinge_y", mount = "rear" }',
        '{ parent = "t", child = "b", symbol = "hinge_z", mount = "side", mirror = true }',
    ]

    def grammar(order):
        return (
            '[grammar]\nname = "two_children"\nlibrary = "parts.toml"\nstart = "START"\n'
            '[symbols]\nnodes = ["START"]\n'
            '[[rule]]\nname = "only"\nlhs = "START"\nroot = "t"\n'
            'nodes = [{ id = "t", symbol = "torso_big" }, { id = "a", symbol = "limb_a" }, { id = "b", symbol = "limb_b" }]\n'
            f"edges = [{', '.join(edges[k] for k in order)}]\n"
        )

    (tmp_path / "x").mkdir()
    (tmp_path / "y").mkdir()
    ab = load_text(tmp_path / "x", grammar([0, 1])).sample(seed=0)
    ba = load_text(tmp_path / "y", grammar([1, 0])).sample(seed=0)
    assert ab.morphology.body_part != ba.morphology.body_part  # bodies are stored in rule order ...
    assert ab.id == ba.id  # ... but the robot is the same


def test_different_robots_have_different_ids(hexapod):
    designs = [hexapod.sample(seed=s, mode="uniform") for s in range(300)]
    strings = {d.morphology.canonical_string() for d in designs}
    ids = {d.id for d in designs}
    assert len(ids) == len(strings) > 290  # ids collide exactly when the robots are the same


def test_mirror_flag_is_part_of_the_id(hexapod):
    m = copy.deepcopy(hexapod.sample(seed=0).morphology)
    original = m.canonical_id()
    m.body_mirrored = ~m.body_mirrored
    assert m.canonical_id() != original


# ---- design files -----------------------------------------------------------------------
@pytest.mark.parametrize("grammar_name", ["hexapod", "small"])
def test_json_round_trip_is_exact(hexapod, small, tmp_path, grammar_name):
    g = hexapod if grammar_name == "hexapod" else small
    for seed in range(10):
        design = g.sample(seed=seed, mode="uniform")
        text = design.to_json()
        for loaded in (Design.from_json(text), Design.from_json(text, grammar=g)):
            assert loaded.id == design.id and loaded.derivation == design.derivation
            assert (loaded.grammar_name, loaded.grammar_fingerprint) == (g.name, g.fingerprint)
            assert_same_morphology(loaded.morphology, design.morphology)
            assert loaded.to_json() == text
        path = tmp_path / f"{design.id}.json"
        design.save(path)
        assert_same_morphology(Design.load(path, grammar=g).morphology, design.morphology)
    assert not list(tmp_path.glob(".*.tmp"))  # the atomic write cleaned up


@pytest.fixture(scope="module")
def design_data(hexapod):
    return json.loads(hexapod.sample(seed=3).to_json())


def corrupt(data, edit):
    data = copy.deepcopy(data)
    edit(data)
    return json.dumps(data)


def drop(key):
    return lambda d: d.pop(key)


def put(key, value):
    return lambda d: d.__setitem__(key, value)


def put_morphology(key, value):
    return lambda d: d["morphology"].__setitem__(key, value)


CORRUPTIONS = {
    "wrong format": (put("format", "urdf"), None, 'not an nlimb design file (expected "format": "nlimb-design")'),
    "wrong version": (put("version", 2), None, "unsupported design format version 2"),
    "edited id": (put("id", "0123456789abcdef"), "id", "does not match the morphology"),
    "missing id": (drop("id"), "id", "missing field"),
    "missing derivation": (drop("derivation"), "derivation", "missing field"),
    "missing morphology": (drop("morphology"), "morphology", "missing field"),
    "morphology not an object": (put("morphology", [1, 2]), None, "'morphology' must be an object"),
    "missing morphology field": (lambda d: d["morphology"].pop("body_mass"), None, "morphology is missing body_mass"),
    "derivation not pairs": (put("derivation", [["START"]]), "derivation", "list of [path, rule] string pairs"),
    "grammar name not a string": (put("grammar", 5), "grammar", "must be a string or null"),
    "scalar instead of an array": (put_morphology("body_mass", 5.0), "morphology.body_mass", "must have shape (N)"),
    "fractional body index": (put_morphology("geom_body", [0] * 7 + [1.5]), "morphology.geom_body", "array of integers"),
    "ragged array": (put_morphology("geom_from", [[0, 0, 0], [0, 0]]), "morphology.geom_from", "array of numbers"),
    "strings in an array": (put_morphology("dof_gear", ["a"]), "morphology.dof_gear", "array of numbers"),
    "wrong row shape": (put_morphology("body_inertia", [[0.0] * 3] * 3), "morphology.body_inertia", "must have shape (N, 3, 3)"),
    "wrong length": (lambda d: d["morphology"]["dof_gear"].pop(), "morphology.dof_gear", "entries for"),
    "parent after child": (lambda d: d["morphology"]["body_parent"].__setitem__(1, 5), "morphology.body_parent", "earlier body"),
    "negative mass": (lambda d: d["morphology"]["body_mass"].__setitem__(0, -1.0), "morphology.body_mass", "must be positive"),
    "non-unit axis": (lambda d: d["morphology"]["dof_axis"].__setitem__(0, [0, 0, 2]), "morphology.dof_axis", "unit vectors"),
    "limits swapped": (lambda d: d["morphology"]["dof_lower"].__setitem__(0, 10.0), "morphology.dof_lower", "above its upper"),
    "non-finite value": (lambda d: d["morphology"]["body_com"].__setitem__(0, [0, 0, None]), "morphology.body_com", "array of numbers"),
    "bad rest height": (put_morphology("rest_root_height", True), "morphology.rest_root_height", "must be a number"),
    # Not covered by the id (which digests only the bodies, joints and capsules): derived instead.
    "edited rest height": (put_morphology("rest_root_height", -50.0), "morphology.rest_root_height", "was edited"),
    "no capsules": (lambda d: [d["morphology"].__setitem__(k, []) for k in ("geom_body", "geom_from", "geom_to", "geom_radius",
                                                                             "geom_density", "geom_friction")],
                    "morphology.geom_body", "at least one capsule"),
}


@pytest.mark.parametrize("name", CORRUPTIONS)
def test_corrupt_design_file(tmp_path, design_data, name):
    edit, field, message = CORRUPTIONS[name]
    path = tmp_path / "design.json"
    path.write_text(corrupt(design_data, edit))
    with pytest.raises(GrammarError) as info:
        Design.load(path)
    text = str(info.value)
    assert text.startswith(f"{path}: ") and message in text and "\n" not in text, text
    if field:
        assert f"field '{field}'" in text, text


@pytest.mark.parametrize(
    "content, message",
    [("{", "not valid JSON"), ("", "not valid JSON"), ("[1, 2]", "not an nlimb design file"), (b"\xff\xfe\x00", "cannot read")],
)
def test_unreadable_design_file(tmp_path, content, message):
    path = tmp_path / "design.json"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(GrammarError, match=message) as info:
        Design.load(path)
    assert str(path) in str(info.value)


def test_missing_design_file(tmp_path):
    with pytest.raises(GrammarError, match="file not found"):
        Design.load(tmp_path / "absent.json")
    with pytest.raises(GrammarError, match="cannot read"):
        Design.load(tmp_path)


def swap_body_sizes(data):
    swap = {"big_body": "small_body", "small_body": "big_body"}
    data["derivation"] = [[p, swap.get(r, r)] for p, r in data["derivation"]]


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d["derivation"].pop(), "does not replay in grammar 'hexapod': design is not complete"),
        (lambda d: d["derivation"].__setitem__(0, ["START", "walk"]), "does not replay in grammar 'hexapod': unknown rule 'walk'"),
        (lambda d: d["derivation"].__setitem__(1, ["START/nowhere", "big_body"]), "no nonterminal at path 'START/nowhere'"),
        # A valid derivation of another robot: the stored morphology and id no longer match it.
        (swap_body_sizes, "derivation gives design"),
    ],
)
def test_derivation_that_does_not_replay(hexapod, design_data, edit, message):
    data = copy.deepcopy(design_data)
    edit(data)
    text = json.dumps(data)
    Design.from_json(text)  # without a grammar only the morphology is checked
    with pytest.raises(GrammarError, match=message):
        Design.from_json(text, grammar=hexapod, source="d.json")


def test_design_from_another_grammar_does_not_replay(hexapod, small):
    with pytest.raises(GrammarError, match="does not replay in grammar 'small'"):
        Design.from_json(hexapod.sample(seed=0).to_json(), grammar=small)


def test_describe_counts_parts_dofs_and_joints(hexapod):
    """The one-line description: bodies by part, then dofs and the joints that carry them (a
    ball joint is one joint of three dofs)."""
    for seed in range(5):
        d = hexapod.sample(seed=seed)
        m = d.morphology
        joints = len(m.body_joint) - 1  # every body but the root hangs on one joint
        text = d.describe()
        assert text.startswith(f"{m.num_bodies} bodies (")
        assert f"; {m.num_dofs} dofs in {joints} joints (" in text
        counted = sum(int(part.split("x ")[0]) for part in text.split(" joints (")[1].rstrip(")").split(", "))
        assert counted == joints
