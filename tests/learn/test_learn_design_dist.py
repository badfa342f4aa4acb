"""Design distribution: exact probabilities against enumeration, the tensorised splice against
PartialDesign, log-prob/entropy against a slow reference, and design PPO on a toy objective."""

from __future__ import annotations

import math
from dataclasses import fields

import pytest
import torch
from grammar_files import LOPSIDED_GRAMMAR, SMALL_GRAMMAR, load_text, recursive_grammar, start_graph_grammar

from nlimb.grammar import Design, load_grammar
from nlimb.learn.design_builder import DesignBuilder
from nlimb.learn.design_dist import DerivationBatch, DesignDistConfig, DesignDistribution
from nlimb.learn.design_ppo import DesignPPO, DesignPPOConfig
from nlimb.learn.grammar_tables import encode_partials

SMALL_TEXTS = {
    "small": SMALL_GRAMMAR,
    "lopsided": LOPSIDED_GRAMMAR,
    "start_graph": start_graph_grammar(),
    "chain4": recursive_grammar(4),  # recursion cut by the depth budget: masks must follow it
}




@pytest.fixture(scope="module")
def hexapod():
    return load_grammar("hexapod")


@pytest.fixture(scope="module")
def small_grammars(tmp_path_factory):
    out = {}
    for name, text in SMALL_TEXTS.items():
        out[name] = load_text(tmp_path_factory.mktemp(name), text)
    return out


def make_dist(grammar, seed=0, order="any", perturb=0.0, **kw):
    torch.manual_seed(seed)
    dist = DesignDistribution(grammar, DesignDistConfig(order=order, **kw))
    if perturb:
        with torch.no_grad():
            dist.rule_embed.weight.normal_(0.0, perturb)
    return dist.eval()


# ---- slow, independent references -----------------------------------------------------
def exact_design_probs(dist):
    """{design id: probability} summed over every expansion order, by a forward DP over all
    partial states (keyed by their set of (path, rule)), with the model run on host-encoded states."""
    g = dist.grammar
    level = {(): (g.start_design(), 1.0)}
    done = {}
    with torch.no_grad():
        while level:
            keys = list(level)
            logp, _ = dist(*encode_partials(g, [level[k][0] for k in keys], pad=dist.pad))
            p = logp.double().exp()
            nxt = {}
            for b, key in enumerate(keys):
                pd, mass = level[key]
                for i, rules in pd.expansions():
                    for r in rules:
                        q = p[b, i * dist.num_rules + r].item()
                        if q == 0.0:
                            continue
                        child = pd.copy().apply(i, r)
                        ck = tuple(sorted(child.derivation))
                        if child.is_complete():
                            d = child.to_design()
                            done[d.id] = done.get(d.id, 0.0) + mass * q
                        elif ck in nxt:
                            nxt[ck] = (nxt[ck][0], nxt[ck][1] + mass * q)
                        else:
                            nxt[ck] = (child, mass * q)
            level = nxt
    return done


@torch.no_grad()
def design_log_prob(dist, derivation, max_states: int = 500_000) -> float:
    """Exact log p(design) under ``dist``, summed over every expansion order, by dynamic programming over
    the partial states of the design's tree (one batched forward pass per depth of the
    derivation). ``derivation``: a :class:`Design` or its (path, rule name) pairs.

    Cost: one forward per order ideal of the tree (about 8e4 for the largest hexapod).
    """
    derivation = getattr(derivation, "derivation", derivation)
    tree = dict(derivation)
    rule_id = {r.name: r.id for r in dist.grammar.rules}

    level = {(): (dist.grammar.start_design(), 0.0)}
    seen = 0
    for _ in range(len(tree)):
        seen += len(level)
        if seen > max_states:
            raise ValueError(f"more than {max_states} partial states; the design is too large for exact probabilities")
        keys = list(level)
        pds = [level[k][0] for k in keys]
        tok, dep, par, lens = (x.to(dist.device) for x in encode_partials(dist.grammar, pds, pad=dist.pad))
        logp, _ = dist(tok, dep, par, lens)
        logp = logp.double().cpu()
        nxt = {}
        for b, key in enumerate(keys):
            pd, mass = level[key]
            for i, rules in pd.expansions():
                path = "/".join(pd.elements()[i].path)
                name = tree.get(path)
                if name is None or rule_id[name] not in rules:
                    continue
                step = float(logp[b, i * dist.num_rules + rule_id[name]])
                if step == -math.inf:  # a pair the model never takes (order="first")
                    continue
                m = mass + step
                nkey = tuple(sorted(key + (path,)))
                if nkey in nxt:
                    a = nxt[nkey][1]
                    nxt[nkey] = (nxt[nkey][0], max(a, m) + math.log1p(math.exp(-abs(a - m))))
                else:
                    nxt[nkey] = (pd.copy().apply(i, rule_id[name]), m)
        level = nxt
    if len(level) != 1 or not next(iter(level.values()))[0].is_complete():
        raise ValueError("the derivation is not a complete design of this grammar")
    return next(iter(level.values()))[1]


def analytic_init_prob(grammar, design):
    """prod over the design's nonterminal occurrences of 1 / (number of rules that fit there)."""
    pd = grammar.start_design()
    p = 1.0
    for path, rule in design.derivation:
        i = next(k for k, e in enumerate(pd.elements()) if "/".join(e.path) == path and not grammar.is_terminal(e.symbol))
        options = dict(pd.expansions())[i]
        p /= len(options)
        pd.apply(i, grammar.rule_by_name[rule].id)
    return p


def naive_steps(dist, choices):
    """Per-step (log-prob, entropy, valid pairs) from PartialDesign: encode each state alone (no
    padding), take <h_i, e_r> for the pairs PartialDesign.expansions() lists, log-softmax by hand."""
    g = dist.grammar
    pd = g.start_design()
    out = []
    with torch.no_grad():
        for p, r in choices:
            tok = torch.tensor([pd.tokens()])
            par = torch.tensor([pd.token_parents()])
            x = dist.symbol_embed(tok) + dist.pos_embed.weight[: tok.shape[1]][None]
            if dist.parent_embed is not None:
                x = x + dist.parent_embed(par + 1)
            h = dist.encoder(x)[0].double()
            pairs = [(i, q) for i, rules in pd.expansions() for q in rules]
            if dist.config.order == "first":
                pairs = [(i, q) for i, q in pairs if i == pairs[0][0]]
            logits = torch.stack([h[i] @ dist.rule_embed.weight[q].double() for i, q in pairs])
            lsm = logits - torch.logsumexp(logits, 0)
            ent = -(lsm.exp() * lsm).sum()
            out.append((float(lsm[pairs.index((p, r))]), float(ent), set(pairs)))
            pd.apply(p, r)
    assert pd.is_complete()
    return out


# ---- the probability model at initialisation -------------------------------------------
@pytest.mark.parametrize("name", list(SMALL_TEXTS))
@pytest.mark.parametrize("order", ["any", "first"])
def test_init_design_probabilities_are_the_per_rule_uniform_process(small_grammars, name, order):
    g = small_grammars[name]
    dist = make_dist(g, order=order)
    probs = exact_design_probs(dist)
    designs = list(g.enumerate())
    assert len(probs) == len(designs) == g.count()
    assert math.isclose(sum(probs.values()), 1.0, rel_tol=1e-6)
    for d in designs:
        assert probs[d.id] == pytest.approx(analytic_init_prob(g, d), rel=1e-5)
    for d in designs[:: max(1, len(designs) // 4)]:  # the library's exact marginal over orders agrees
        assert math.exp(design_log_prob(dist, d)) == pytest.approx(probs[d.id], rel=1e-5)


def test_trained_probabilities_still_sum_to_one(small_grammars):
    g = small_grammars["small"]
    for order in ("any", "first"):
        dist = make_dist(g, seed=3, order=order, perturb=1.0)
        probs = exact_design_probs(dist)
        assert math.isclose(sum(probs.values()), 1.0, rel_tol=1e-6)
        assert max(probs.values()) > 3 * (1 / 36)  # genuinely non-uniform
        d = next(iter(g.enumerate()))
        assert math.exp(design_log_prob(dist, d)) == pytest.approx(probs[d.id], rel=1e-4)
        if order == "first":  # one derivation per design: its log-prob is the design's
            rec = dist.sample(64, torch.Generator().manual_seed(0))
            for des, lp in zip(DesignBuilder(g).designs(rec), rec.log_prob.tolist()):
                assert math.exp(lp) == pytest.approx(probs[des.id], rel=1e-4)


def test_init_hexapod_derivation_and_design_probabilities(hexapod):
    dist = make_dist(hexapod)
    rec = dist.sample(64, torch.Generator().manual_seed(1))
    for k, (choices, lp) in enumerate(zip(rec.choices(), rec.log_prob.tolist())):
        pd = hexapod.start_design()
        expect = 0.0
        for p, r in choices:
            expect -= math.log(sum(len(rs) for _, rs in pd.expansions()))  # uniform over all pairs
            pd.apply(p, r)
        assert lp == pytest.approx(expect, abs=1e-4)
    # The marginal over orders equals the per-rule-uniform product on real hexapod designs: two
    # segments with one-link legs (6 bodies) and three segments with one-link legs (9 bodies).
    designs = {d.morphology.num_bodies: d for d in DesignBuilder(hexapod).designs(rec)}
    for d in (designs[6], designs[9]):
        assert math.exp(design_log_prob(dist, d)) == pytest.approx(analytic_init_prob(hexapod, d), rel=1e-4)


# ---- sampling against PartialDesign ------------------------------------------------------
@pytest.mark.parametrize("name", ["hexapod", "start_graph", "chain4"])
@pytest.mark.parametrize("order", ["any", "first"])
def test_splice_log_prob_and_entropy_match_partial_design(hexapod, small_grammars, name, order):
    g = hexapod if name == "hexapod" else small_grammars[name]
    dist = make_dist(g, seed=1, order=order, perturb=0.7)
    rec = dist.sample(24 if name == "hexapod" else 48, torch.Generator().manual_seed(2))
    designs = DesignBuilder(g).designs(rec)
    recomputed, rec_ent = dist.log_prob(rec)
    torch.testing.assert_close(recomputed, rec.log_prob, atol=1e-5, rtol=0)
    torch.testing.assert_close(rec_ent, rec.entropy, atol=1e-5, rtol=0)
    for n, choices in enumerate(rec.choices()):
        pd = g.start_design()
        for t, (p, r) in enumerate(choices):
            m = int(rec.lengths[n, t])
            assert rec.tokens[n, t, :m].tolist() == pd.tokens()
            assert rec.parent[n, t, :m].tolist() == pd.token_parents()
            assert rec.depth[n, t, :m].tolist() == [e.depth for e in pd.elements()]
            assert (rec.tokens[n, t, m:] == dist.pad).all()
            pd.apply(p, r)
        m = int(rec.final_lengths[n])
        assert rec.final_tokens[n, :m].tolist() == pd.tokens()
        assert pd.is_complete() and pd.to_design().id == designs[n].id
        naive = naive_steps(dist, choices)
        assert sum(s[0] for s in naive) == pytest.approx(float(rec.log_prob[n]), abs=1e-4)
        for t, (lp, ent, pairs) in enumerate(naive):
            assert float(rec.log_probs[n, t]) == pytest.approx(lp, abs=1e-5)
            assert float(rec.entropies[n, t]) == pytest.approx(ent, abs=1e-5)
            # the model's valid mask is exactly PartialDesign's (position, rule) pairs
            tok, dep, par, lens = (x[n : n + 1, t] for x in (rec.tokens, rec.depth, rec.parent, rec.lengths))
            _, valid = dist(tok, dep, par, lens)
            got = {(int(k) // dist.num_rules, int(k) % dist.num_rules) for k in valid[0].nonzero()[:, 0]}
            assert got == pairs
    assert (rec.step_mask.sum(1) == rec.num_steps).all()
    assert (rec.log_probs[~rec.step_mask] == 0).all()


def test_sample_frequencies_match_exact_probabilities(small_grammars):
    """The sampler draws designs with the probabilities the model assigns (chi-square)."""
    from scipy.stats import chisquare

    g = small_grammars["lopsided"]
    dist = make_dist(g, seed=2, perturb=1.0)
    probs = exact_design_probs(dist)
    n = 20000
    designs = DesignBuilder(g).designs(dist.sample(n, torch.Generator().manual_seed(0)))
    counts = {i: 0 for i in probs}
    for d in designs:
        counts[d.id] += 1
    ids = sorted(probs)
    expected = torch.tensor([probs[i] for i in ids], dtype=torch.float64) * n
    observed = torch.tensor([counts[i] for i in ids], dtype=torch.float64)
    expected *= observed.sum() / expected.sum()
    assert chisquare(observed.numpy(), expected.numpy()).pvalue > 1e-3


def test_seeded_sampling_is_reproducible(hexapod):
    dist = make_dist(hexapod, perturb=0.3)
    a = dist.sample(128, torch.Generator().manual_seed(7))
    b = dist.sample(128, torch.Generator().manual_seed(7))
    c = dist.sample(128, torch.Generator().manual_seed(8))
    assert torch.equal(a.positions, b.positions) and torch.equal(a.rules, b.rules) and torch.equal(a.tokens, b.tokens)
    assert torch.equal(a.log_probs, b.log_probs)
    assert not torch.equal(a.rules, c.rules)


def test_replay_cat_and_design_cache(hexapod):
    dist = make_dist(hexapod, perturb=0.3)
    a = dist.sample(32, torch.Generator().manual_seed(0))
    b = dist.sample(16, torch.Generator().manual_seed(1))
    re = dist.replay(a.positions, a.rules, a.num_steps)
    assert torch.equal(re.tokens, a.tokens) and torch.equal(re.num_steps, a.num_steps)
    torch.testing.assert_close(re.log_prob, a.log_prob, atol=1e-5, rtol=0)
    both = DerivationBatch.cat([a, b], dist.pad)
    assert len(both) == 48 and both.choices()[:32] == a.choices() and both.choices()[32:] == b.choices()
    torch.testing.assert_close(dist.log_prob(both)[0], torch.cat([a.log_prob, b.log_prob]), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="not valid"):
        dist.replay(torch.full_like(a.positions, 5), a.rules)
    # The same derivation, or another order of the same tree, gives the same Design object.
    builder = DesignBuilder(hexapod)
    d1 = builder.designs(a)
    assert all(x is y for x, y in zip(d1, builder.designs(a.choices())))
    pd = hexapod.start_design()
    order = []
    while not pd.is_complete():  # the last nonterminal first: a different order
        i, rules = pd.expansions()[-1]
        path = "/".join(pd.elements()[i].path)
        rule = dict(d1[0].derivation).get(path)
        r = hexapod.rule_by_name[rule].id
        order.append((i, r))
        pd.apply(i, r)
    assert tuple(order) != a.choices(0)
    assert builder.designs([tuple(order)])[0] is d1[0]


def test_greedy_top_designs_and_entropy(hexapod):
    dist = make_dist(hexapod, order="first")
    builder = DesignBuilder(hexapod)
    design, lp = builder.most_likely_design(dist)
    assert lp == pytest.approx(math.log(analytic_init_prob(hexapod, design)), abs=1e-4)
    top = builder.top_designs(dist, 3, num_samples=256, generator=torch.Generator().manual_seed(0))
    assert len(top) == 3 and top[0][1] >= top[1][1] >= top[2][1]
    for d, p, _ in top:
        assert p == pytest.approx(analytic_init_prob(hexapod, d), rel=1e-4)
    # At init the rule entropy is H(design) exactly: E sum_x log n(x), and with order="first" the
    # derivation entropy equals it; with "any" it is larger (order randomness).
    e_first = dist.entropy(512, torch.Generator().manual_seed(0))
    assert e_first["derivation"] == pytest.approx(e_first["rule"], abs=1e-4)
    e_any = make_dist(hexapod).entropy(512, torch.Generator().manual_seed(0))
    assert e_any["derivation"] > e_any["rule"] + 5
    # H(design) at init: log 2 (segments) + E[segments] (body, shoulder, leg) + E[body joints] log 4
    leg = math.log(2) + math.log(2) + 0.5 * (math.log(4) + math.log(2))
    h = math.log(2) + 2.5 * (2 * math.log(2) + leg) + 1.5 * math.log(4)
    for e in (e_first, e_any):
        assert e["rule"] == pytest.approx(h, rel=0.05)


def test_checkpoint_refuses_another_grammar(hexapod, small_grammars):
    a = make_dist(hexapod, perturb=0.5)
    b = make_dist(hexapod)
    b.load_state_dict(a.state_dict())
    torch.testing.assert_close(b.rule_embed.weight, a.rule_embed.weight)
    other = DesignDistribution(small_grammars["small"])
    state = {k: v for k, v in other.state_dict().items()}
    with pytest.raises(ValueError, match="grammar"):
        b.load_state_dict(state, strict=False)


# ---- design PPO -------------------------------------------------------------------------
def toy_return(design):
    m = design.morphology
    return float(m.num_bodies + m.num_dofs)


def test_design_ppo_moves_probability_to_the_best_designs(small_grammars):
    g = small_grammars["small"]
    dist = make_dist(g)
    designs = list(g.enumerate())
    best_value = max(toy_return(d) for d in designs)
    best = {d.id for d in designs if toy_return(d) == best_value}
    # 16 best designs (double, long legs, ball joints; any parts): 1/2 * 1/2 * (1/3)^2 at init
    p0 = sum(analytic_init_prob(g, d) for d in designs if d.id in best)
    assert p0 == pytest.approx(1 / 36, rel=1e-9)
    ppo = DesignPPO(dist, DesignPPOConfig(num_epochs=4, num_minibatches=4))
    gen = torch.Generator().manual_seed(0)
    builder = DesignBuilder(g)
    for _ in range(4):
        designs_n, rec = builder.sample_designs(dist, 128, gen)
        stats = ppo.update(rec, torch.tensor([toy_return(d) for d in designs_n]))
    p1 = sum(p for i, p in exact_design_probs(dist).items() if i in best)
    assert p1 > 0.3, (p0, p1)  # from 0.028
    assert set(stats) >= {"policy_loss", "entropy", "approx_kl", "clip_fraction", "return_mean"}
    assert all(math.isfinite(v) for v in stats.values())
    # The estimator (r - 1) - log r is never negative: only a policy that moved makes it positive.
    assert 0.0 <= stats["clip_fraction"] <= 1.0 and 0.0 < stats["approx_kl"] < 0.5
    assert builder.most_likely_design(dist)[0].id in best


def test_design_ppo_update_is_a_pure_function(hexapod):
    """Same records, returns and seed -> bit-identical parameters (what ranks need)."""
    results = []
    for _ in range(2):
        dist = make_dist(hexapod, seed=5)
        rec = dist.sample(64, torch.Generator().manual_seed(3))
        returns = torch.arange(64, dtype=torch.float32) % 7
        ppo = DesignPPO(dist, DesignPPOConfig(num_epochs=2, num_minibatches=2))
        s1 = ppo.update(rec, returns)
        s2 = ppo.update(rec, returns, generator=torch.Generator().manual_seed(11))
        results.append(([p.detach().clone() for p in dist.parameters()], s1, s2))
    for x, y in zip(results[0][0], results[1][0]):
        assert torch.equal(x, y)
    assert results[0][1] == results[1][1] and results[0][2] == results[1][2]
    assert results[0][1]["approx_kl"] > 0  # the policy moved from the sampler's
    # With a zero learning rate nothing moves: the ratio stays 1 and the estimate is exactly 0.
    still = make_dist(hexapod, seed=5)
    frozen = DesignPPO(still, DesignPPOConfig(num_epochs=2, num_minibatches=2, learning_rate=0.0)).update(rec, returns)
    assert frozen["approx_kl"] == pytest.approx(0.0, abs=1e-7) and frozen["clip_fraction"] == 0.0
    with pytest.raises(ValueError, match="one return per design"):
        ppo.update(rec, returns[:10])


# ---- a large batch ----------------------------------------------------------------------
def test_sample_2048_hexapod_designs(hexapod):
    dist = make_dist(hexapod)
    rec = dist.sample(2048, torch.Generator().manual_seed(0))
    designs = DesignBuilder(hexapod).designs(rec)
    assert len(designs) == 2048 and all(d.morphology.num_bodies >= 6 for d in designs)
    # ~1,920 distinct of 6M designs at the initial distribution (seeds 0-2); a sampler stuck on
    # a few rules gives far fewer.
    assert len({d.id for d in designs}) > 1800
    for d in designs[::128]:  # each one a derivation of the grammar
        assert Design.from_json(d.to_json(), grammar=hexapod).id == d.id


def test_records_checkpoint_state_restores_every_field(hexapod):
    """Checkpoints keep the choices and the sampler's log-probs; restore replays the rest."""
    dist = make_dist(hexapod, perturb=0.3)
    rec = dist.sample(32, torch.Generator().manual_seed(0))
    saved = rec.checkpoint_state()
    with torch.no_grad():  # restore must give the sampling-time log-probs, not the current ones
        for p in dist.parameters():
            p.add_(0.1)
    back = dist.restore(saved)
    for f in fields(DerivationBatch):
        x, y = getattr(back, f.name), getattr(rec, f.name)
        assert x.dtype == y.dtype and torch.equal(x, y), f.name
    full = sum(getattr(rec, f.name).numel() * getattr(rec, f.name).element_size() for f in fields(DerivationBatch))
    assert sum(v.numel() * v.element_size() for v in saved.values()) < full / 10
