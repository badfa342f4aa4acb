"""Exact design counts, size bounds and sampling (seeded, per-rule and uniform over designs)."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
from grammar_files import (
    LOPSIDED_COUNT,
    LOPSIDED_GRAMMAR,
    SMALL_COUNT,
    SMALL_GRAMMAR,
    branching_grammar,
    chain_count,
    load_text,
    one_part_rule,
    recursive_grammar,
    start_graph_grammar,
)
from scipy.stats import chisquare

from nlimb.grammar import Design, GrammarError, Sizes, load_grammar
from nlimb.grammar.grammar import ASSETS


@pytest.fixture(scope="module")
def hexapod():
    return load_grammar("hexapod")


def enumerate_checked(grammar):
    """All designs by brute force, asserting that no two derivations give the same robot."""
    designs = list(grammar.enumerate())
    assert len({d.id for d in designs}) == len(designs)
    return designs


# ---- counting ---------------------------------------------------------------------------
def test_count_matches_enumeration(tmp_path):
    g = load_text(tmp_path, SMALL_GRAMMAR)
    assert g.count() == SMALL_COUNT == len(enumerate_checked(g))


def test_start_graph_instead_of_start_symbol(tmp_path):
    g = load_text(tmp_path, start_graph_grammar())
    designs = enumerate_checked(g)
    assert g.count() == 2 * 3 * 14 == len(designs)
    assert g.max_sizes.bodies == 5  # torso + two mirrored two-link legs
    assert all(Design.from_json(d.to_json(), grammar=g).id == d.id for d in designs[::7])


def test_reference_count(hexapod):
    leg = 2 + 2 * 4 * 2
    segment = 2 * 2 * leg
    assert hexapod.count() == segment**2 * 4 + segment**3 * 16 == 5_992_704


def test_depth_limit_on_the_reference_grammar(tmp_path):
    # Depth 4 leaves no room for a leg's second link: 8 options per segment instead of 72.
    text = (ASSETS / "hexapod.toml").read_text().replace('start = "START"', 'start = "START"\nmax_depth = 4')
    (tmp_path / "shallow.toml").write_text(text)  # parts.toml is found among the built-in assets
    g = load_grammar(tmp_path / "shallow.toml")
    assert g.count() == 8**2 * 4 + 8**3 * 16
    assert all(g.sample(seed=s, mode="uniform").morphology.num_bodies <= 9 for s in range(10))


# ---- ambiguity: one design, two derivations ----------------------------------------------
# Two children at one mount with one joint: swapping their subtrees is another derivation.
TWINS = branching_grammar(3).replace('symbol = "hinge_z"', 'symbol = "hinge_y"')
# CHAIN -> limb_a directly, or through an extra nonterminal: two derivations of one limb.
DETOUR = (recursive_grammar(3).replace('nodes = ["CHAIN"]', 'nodes = ["CHAIN", "DETOUR"]')
          + one_part_rule("detour", "CHAIN", "DETOUR") + one_part_rule("detour_end", "DETOUR", "limb_a"))


@pytest.mark.parametrize("text", [SMALL_GRAMMAR, LOPSIDED_GRAMMAR, recursive_grammar(4), start_graph_grammar(),
                                  branching_grammar(3), TWINS, DETOUR],
                         ids=["small", "lopsided", "chain", "start-graph", "branching", "twins", "detour"])
def test_ambiguity_counts_designs_exactly(tmp_path, text):
    g = load_text(tmp_path, text)
    designs = {d.id for d in g.enumerate()}
    assert g.ambiguity.designs == len(designs)
    assert g.ambiguity.status == ("unambiguous" if len(designs) == g.count() else "ambiguous")


def test_ambiguous_grammars_are_detected(tmp_path):
    twins, detour = load_text(tmp_path, TWINS), load_text(tmp_path, DETOUR)
    assert twins.count() == 9 and twins.ambiguity.designs == 7 and "'TREE'" in twins.ambiguity.reason
    assert detour.ambiguity.status == "ambiguous" and "'CHAIN'" in detour.ambiguity.reason
    for g in (twins, detour):
        with pytest.raises(GrammarError, match="ambiguous .* not uniform over designs"):
            g.sample(seed=0, mode="uniform")
        g.sample(seed=0, mode="rules")  # the rule-uniform distribution needs no count


def test_ambiguity_beyond_enumeration(tmp_path, hexapod):
    # Too many designs to enumerate: decided from the structure (distinct mounts and joints
    # among siblings, rules whose roots or shapes differ), or proved by a repeated subtree.
    assert hexapod.ambiguity.status == "unambiguous" and hexapod.ambiguity.designs == hexapod.count()
    wide = load_text(tmp_path, branching_grammar(6))
    assert wide.count() > 10**25 and wide.ambiguity.status == "unambiguous"
    twins = load_text(tmp_path, TWINS.replace("max_depth = 3", "max_depth = 6"))
    assert twins.ambiguity.status == "ambiguous" and twins.ambiguity.designs is None
    assert load_text(tmp_path, recursive_grammar(200)).ambiguity.status == "unambiguous"


def test_recursive_grammar_is_infinite_without_a_depth(tmp_path):
    g = load_text(tmp_path, recursive_grammar())
    assert g.recursive and g.count() == math.inf


@pytest.mark.parametrize("depth", [1, 2, 3, 4])
def test_recursive_grammar_count_with_depth(tmp_path, depth):
    g = load_text(tmp_path, recursive_grammar(depth))
    designs = enumerate_checked(g)
    assert g.count() == chain_count(depth) == len(designs)
    assert max(d.morphology.num_bodies for d in designs) == depth


@pytest.mark.parametrize("text", [SMALL_GRAMMAR, recursive_grammar(4)], ids=["small", "chain"])
def test_max_and_min_sizes_are_attained_bounds(tmp_path, text):
    g = load_text(tmp_path, text)
    sizes = [
        (m.num_bodies, m.num_joints, m.num_dofs, m.num_geoms) for m in (d.morphology for d in enumerate_checked(g))
    ]
    assert g.max_sizes == Sizes(*np.max(sizes, axis=0))
    assert g.min_sizes == Sizes(*np.min(sizes, axis=0))


def test_reference_max_sizes(hexapod):
    assert hexapod.max_sizes == Sizes(bodies=15, joints=14, dofs=30, geoms=18)
    assert hexapod.min_sizes == Sizes(bodies=6, joints=5, dofs=5, geoms=8)


# ---- sampling ---------------------------------------------------------------------------
def rules_mode_probability(grammar, design) -> float:
    """Probability of a design under mode="rules": a uniform pick among the applicable rules at each step."""
    pd = grammar.start_design()
    p = 1.0
    for path, rule in design.derivation:
        options = dict(pd.expansions())
        index = next(i for i in options if "/".join(pd.elements()[i].path) == path)
        p /= len(options[index])
        pd.apply_path(path, rule)
    return p


def sample_counts(grammar, designs, n, mode, seed):
    rng = np.random.default_rng(seed)
    counts = Counter(grammar.sample(rng=rng, mode=mode).id for _ in range(n))
    assert set(counts) <= {d.id for d in designs}
    return np.array([counts[d.id] for d in designs], float)


@pytest.mark.parametrize("text, n_designs, n", [(LOPSIDED_GRAMMAR, LOPSIDED_COUNT, 2500), (recursive_grammar(3), chain_count(3), 1500)])
def test_uniform_mode_is_uniform_over_designs(tmp_path, text, n_designs, n):
    g = load_text(tmp_path, text)
    designs = enumerate_checked(g)
    assert len(designs) == n_designs
    observed = sample_counts(g, designs, n, "uniform", seed=1)
    rules_p = np.array([rules_mode_probability(g, d) for d in designs])
    assert rules_p.sum() == pytest.approx(1.0)
    assert rules_p.max() / rules_p.min() > 10  # the two modes really differ on this grammar
    assert chisquare(observed, np.full(len(designs), n / len(designs))).pvalue > 0.01
    assert chisquare(observed, rules_p * n).pvalue < 1e-9  # and the test can tell them apart


def test_rules_mode_picks_rules_uniformly(tmp_path):
    g = load_text(tmp_path, LOPSIDED_GRAMMAR)
    designs = enumerate_checked(g)
    n = 2500
    observed = sample_counts(g, designs, n, "rules", seed=2)
    rules_p = np.array([rules_mode_probability(g, d) for d in designs])
    bare = next(i for i, d in enumerate(designs) if d.morphology.num_bodies == 1)
    assert rules_p[bare] == 0.5
    assert chisquare(observed, rules_p * n).pvalue > 0.01
    assert chisquare(observed, np.full(len(designs), n / len(designs))).pvalue < 1e-9


def test_rules_mode_respects_the_depth_limit(tmp_path):
    g = load_text(tmp_path, recursive_grammar(3))
    designs = enumerate_checked(g)
    n = 1500
    observed = sample_counts(g, designs, n, "rules", seed=3)
    assert chisquare(observed, np.array([rules_mode_probability(g, d) for d in designs]) * n).pvalue > 0.01


@pytest.mark.parametrize("mode", ["rules", "uniform"])
def test_seeded_sampling_is_reproducible(hexapod, mode):
    first = [hexapod.sample(seed=s, mode=mode).to_json() for s in range(20)]
    again = [load_grammar("hexapod").sample(seed=s, mode=mode).to_json() for s in range(20)]
    assert first == again
    assert len(set(first)) > 15  # seeds do matter
    from_rng = hexapod.sample(rng=np.random.default_rng(7), mode=mode)
    assert from_rng.to_json() == hexapod.sample(seed=7, mode=mode).to_json()


def test_samples_are_complete_designs_of_the_grammar(hexapod):
    for s in range(20):
        d = hexapod.sample(seed=s)
        assert d.grammar_name == "hexapod" and d.grammar_fingerprint == hexapod.fingerprint
        m = d.morphology
        assert 6 <= m.num_bodies <= 15 and 5 <= m.num_dofs <= 30 and m.num_joints == m.num_bodies - 1
