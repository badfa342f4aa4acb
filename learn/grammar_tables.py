"""The grammar's tensor tables: derivation states as padded tensors, and rule application.

A derivation state is the partial graph flattened depth first into symbol tokens
(:meth:`PartialDesign.tokens`), with each token's depth and parent index. On the device, a
batch of states is padded ``(N, L)`` tensors of symbol ids, depths and parent indices.
:class:`GrammarTables` holds the grammar as integer tables: each rule's replacement tokens,
which rules may expand which symbol at which depth, the start state and the longest state and
derivation. Applying rule r at token p is a splice: the token is replaced by the rule's
fragment tokens (a node rule; the node's existing child edges and subtrees follow them
unchanged) or by the joint symbol in place (an edge rule), which :func:`splice` does with one
gather for the whole batch. :func:`encode_partials` encodes host :class:`PartialDesign`
objects the slow, independent way (tests and exact probabilities).
"""

from __future__ import annotations

from typing import Sequence

import torch

__all__ = ["GrammarTables", "encode_partials", "splice"]


# ---- grammar tables ----------------------------------------------------------------------
def _fragment_dfs(frag, symbol_id):
    """Depth-first (symbol id, local parent index) of a fragment, as PartialDesign lays it out."""
    toks, parents = [], []

    def visit(node_id, parent):
        me = len(toks)
        toks.append(symbol_id[frag.node(node_id).symbol])
        parents.append(parent)
        for e in frag.children(node_id):
            edge = len(toks)
            toks.append(symbol_id[e.symbol])
            parents.append(me)
            visit(e.child, edge)

    visit(frag.root, -1)
    return toks, parents


class GrammarTables:
    """Integer tables of a grammar for tensorised derivation (CPU tensors; the model keeps copies).

    - ``frag_tokens[r, k]``, ``frag_parent[r, k]`` (local parent, -1 at the fragment root),
      ``frag_len[r]``: rule r's replacement tokens (an edge rule: its joint symbol, length 1);
    - ``depth_inc[r]``: 1 for node rules (fragment elements are one level deeper), 0 for edge rules;
    - ``valid[s, d, r]``: rule r expands symbol s at depth d and fits the remaining budget
      (``s == pad`` and terminals: all false);
    - ``max_len`` / ``max_steps``: the longest token sequence / derivation of the grammar
      (lengths never shrink, so ``max_len`` bounds every partial state too);
    - the start state's tokens, depths and parents.
    """

    def __init__(self, grammar):
        if grammar.max_depth is None:
            raise ValueError(
                f"grammar '{grammar.name}' can recurse without bound; set [grammar] max_depth to "
                "sample it with fixed-size tensors"
            )
        self.grammar = grammar
        self.num_symbols = S = len(grammar.symbols)
        self.num_rules = R = len(grammar.rules)
        self.pad = S  # an extra symbol id for padding
        self.max_depth = D = grammar.max_depth
        sid = grammar.symbol_id
        frags = []
        for r in grammar.rules:
            if r.is_edge_rule:
                frags.append(([sid[r.joint]], [-1]))
            else:
                frags.append(_fragment_dfs(r.fragment, sid))
        fmax = max(len(t) for t, _ in frags)
        self.frag_len = torch.tensor([len(t) for t, _ in frags], dtype=torch.long)
        self.frag_tokens = torch.full((R, fmax), self.pad, dtype=torch.long)
        self.frag_parent = torch.full((R, fmax), -1, dtype=torch.long)
        for k, (t, p) in enumerate(frags):
            self.frag_tokens[k, : len(t)] = torch.tensor(t)
            self.frag_parent[k, : len(p)] = torch.tensor(p)
        self.depth_inc = torch.tensor([0 if r.is_edge_rule else 1 for r in grammar.rules], dtype=torch.long)
        self.rule_lhs = torch.tensor([sid[r.lhs] for r in grammar.rules], dtype=torch.long)
        # Depths run 1..D for nonterminals; terminals made by a rule at depth D sit at D + 1.
        self.valid = torch.zeros((S + 1, D + 2, R), dtype=torch.bool)
        for r in grammar.rules:
            for d in range(1, D + 1):
                self.valid[sid[r.lhs], d, r.id] = grammar.rule_fits(r, D - d + 1)
        pd = grammar.start_design()
        self.start_tokens = torch.tensor(pd.tokens(), dtype=torch.long)
        self.start_parent = torch.tensor(pd.token_parents(), dtype=torch.long)
        self.start_depth = torch.tensor([e.depth for e in pd.elements()], dtype=torch.long)
        self.max_len, self.max_steps = self._bounds(pd)

    def _bounds(self, pd) -> tuple[int, int]:
        g = self.grammar
        length, steps = {}, {}

        def grow(sym, budget):
            """(most tokens, most expansions) an element of ``sym`` with ``budget`` levels can become."""
            if g.is_terminal(sym):
                return 1, 0
            key = (sym, budget)
            if key not in length:
                best_l, best_s = 0, 0
                for r in g.rules_for(sym):
                    if not g.rule_fits(r, budget):
                        continue
                    if r.is_edge_rule:
                        best_l, best_s = max(best_l, 1), max(best_s, 1)
                        continue
                    kids = [grow(c, budget - 1) for c in r.child_symbols()]
                    best_l = max(best_l, sum(k[0] for k in kids))
                    best_s = max(best_s, 1 + sum(k[1] for k in kids))
                length[key], steps[key] = best_l, best_s
            return length[key], steps[key]

        total_l = total_s = 0
        for i, e in enumerate(pd.elements()):
            l, s = grow(e.symbol, pd.budget(i))
            total_l, total_s = total_l + l, total_s + s
        return total_l, total_s

    def to(self, device) -> dict[str, torch.Tensor]:
        names = ("frag_len", "frag_tokens", "frag_parent", "depth_inc", "valid", "start_tokens", "start_parent", "start_depth")
        return {n: getattr(self, n).to(device) for n in names}


def encode_partials(grammar, partials: Sequence, length: int | None = None, pad: int | None = None):
    """Padded (tokens, depth, parent, lengths) tensors of host :class:`PartialDesign` objects.

    The slow, independent encoding (tests, exact probabilities); sampling never uses it.
    """
    pad = len(grammar.symbols) if pad is None else pad
    n = len(partials)
    lens = [len(pd.elements()) for pd in partials]
    L = max(lens) if length is None else length
    tok = torch.full((n, L), pad, dtype=torch.long)
    dep = torch.zeros((n, L), dtype=torch.long)
    par = torch.full((n, L), -1, dtype=torch.long)
    for k, pd in enumerate(partials):
        m = lens[k]
        tok[k, :m] = torch.tensor(pd.tokens())
        dep[k, :m] = torch.tensor([e.depth for e in pd.elements()])
        par[k, :m] = torch.tensor(pd.token_parents())
    return tok, dep, par, torch.tensor(lens, dtype=torch.long)


def splice(tables: dict, tok, dep, par, length, pos, rule, pad: int):
    """Apply ``rule[n]`` at token ``pos[n]`` of every state n at once (a gather, no Python loop).

    ``tables`` holds ``frag_len``, ``frag_tokens``, ``frag_parent``, ``depth_inc`` on the states'
    device. Returns new (tok, dep, par, length); rows must have room (``length + f - 1 <= L``).
    """
    N, L = tok.shape
    f = tables["frag_len"][rule][:, None]  # (N, 1)
    p = pos[:, None]
    j = torch.arange(L, device=tok.device)[None, :]
    in_frag = (j >= p) & (j < p + f)
    after = j >= p + f
    src = torch.where(after, j - f + 1, j).clamp_(0, L - 1)
    k = (j - p).clamp(0, tables["frag_tokens"].shape[1] - 1)
    ftok = tables["frag_tokens"][rule].gather(1, k)
    fpar = tables["frag_parent"][rule].gather(1, k)
    old_par = par.gather(1, src)
    at_p = lambda x: x.gather(1, p)  # noqa: E731  (value at the expanded token, (N, 1))
    new_tok = torch.where(in_frag, ftok, tok.gather(1, src))
    new_dep = torch.where(in_frag, at_p(dep) + tables["depth_inc"][rule][:, None], dep.gather(1, src))
    frag_parent = torch.where(fpar < 0, at_p(par), p + fpar)
    # Tokens after the fragment: parents beyond p shift with it; the node's own children keep
    # pointing at p, which is now the fragment's root.
    shifted = old_par + (f - 1) * (old_par > p)
    new_par = torch.where(in_frag, frag_parent, torch.where(after, shifted, old_par))
    new_len = length + f[:, 0] - 1
    live = j < new_len[:, None]
    new_tok = torch.where(live, new_tok, pad)
    new_dep = torch.where(live, new_dep, 0)
    new_par = torch.where(live, new_par, -1)
    return new_tok, new_dep, new_par, new_len
