"""Whether a grammar is ambiguous: whether two derivations can give the same robot.

``count()`` and uniform sampling work on derivation trees; they count and sample designs only
if every design has one derivation. Two derivations meet when two rules of a nonterminal can
make the same subtree, when an edge rule repeats another's joint, or when a node's children can
be told apart only by their order (two edges at one mount, or a fragment's edge at a mount its
node's own expansion also fills): the robot keeps no order among a node's children.

The check works on *values*: a node is (part, sorted child edges), an edge (mount, mirror,
joint, child). Bottom-up, for each nonterminal and depth budget, it builds the map value ->
number of derivations while that map stays under :data:`VALUE_LIMIT` entries; a count of two is
a proof of ambiguity. Where a map grows past the limit, a rule is still one-to-one if its
fragment's children sit at distinct mounts (no order to lose) and its children are; and two
rules still never meet if their *shapes* (values with every joint replaced by one wildcard,
far fewer) never do. Otherwise the answer is "unknown".
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

VALUE_LIMIT = 10_000  # entries of one value map; past it the check reasons on structure instead
WILDCARD = "*"  # every joint, in shapes
ROOT_ROUNDS = 64  # fixpoint rounds for the parts and mounts a root can end up with


@dataclass(frozen=True)
class Ambiguity:
    """The verdict. ``designs`` is the exact number of distinct designs where it is known;
    ``reason`` says where two derivations meet (ambiguous) or what could not be decided."""

    status: Literal["unambiguous", "ambiguous", "unknown"]
    designs: int | None
    reason: str = ""


class _Values:
    """Value maps of one grammar, exact (``shapes=False``) or with joints wildcarded."""

    def __init__(self, grammar, shapes: bool):
        self.g = grammar
        self.shapes = shapes
        self.ids: dict[tuple, int] = {}  # interned values: equal robots get equal ids
        self.values: list[tuple] = []  # id -> value
        self.memo: dict[tuple, dict[int, int] | None] = {}  # (symbol, budget) -> values
        self.rule_memo: dict[tuple, dict[int, int] | None] = {}  # (rule id, budget) -> values

    def intern(self, value: tuple) -> int:
        found = self.ids.get(value)
        if found is None:
            found = self.ids[value] = len(self.values)
            self.values.append(value)
        return found

    def symbol(self, s: str, budget: int) -> dict[int, int] | None:
        """value id -> derivations of nonterminal ``s`` within ``budget`` levels (None: too many)."""
        key = (s, budget)
        if key not in self.memo:
            total: dict[int, int] | None = {}
            for r in self.g.rules_for(s):
                if budget < 1 or not self.g.rule_fits(r, budget):
                    continue
                values = self.rule(r, budget)
                if values is None:
                    total = None
                    break
                for v, n in values.items():
                    total[v] = total.get(v, 0) + n
                if len(total) > VALUE_LIMIT:
                    total = None
                    break
            self.memo[key] = total
        return self.memo[key]

    def rule(self, r, budget: int) -> dict[int, int] | None:
        key = (r.id, budget)
        if key not in self.rule_memo:
            self.rule_memo[key] = ({self.intern(("j", WILDCARD if self.shapes else r.joint)): 1} if r.is_edge_rule
                                   else self.fragment(r.fragment, budget - 1))
        return self.rule_memo[key]

    def fragment(self, frag, budget: int) -> dict[int, int] | None:
        """Values of a fragment's root whose nonterminals get ``budget`` levels."""

        def node(nid) -> dict | None:
            sym = frag.node(nid).symbol
            base = {self.intern(("n", sym, ())): 1} if self.g.is_terminal(sym) else self.symbol(sym, budget)
            if base is None:
                return None
            parts, size = [base], len(base)
            for e in frag.children(nid):
                child = node(e.child)
                joints = ({self.intern(("j", WILDCARD if self.shapes else e.symbol)): 1} if self.g.is_terminal(e.symbol)
                          else self.symbol(e.symbol, budget))
                if child is None or joints is None:
                    return None
                size *= len(joints) * len(child)
                if size > VALUE_LIMIT:  # before building anything of that size
                    return None
                parts.append({self.intern(("e", e.mount, e.mirror, j, c)): nj * nc
                              for (j, nj), (c, nc) in itertools.product(joints.items(), child.items())})
            out: dict[int, int] = {}
            for combo in itertools.product(*(p.items() for p in parts)):
                (v, n), edges = combo[0], combo[1:]
                _, part, own = self.values[v]
                merged = self.intern(("n", part, tuple(sorted(own + tuple(e for e, _ in edges)))))
                count = n
                for _, m in edges:
                    count *= m
                out[merged] = out.get(merged, 0) + count
            return out

        return node(frag.root)


def reached_pairs(grammar) -> list[tuple[str, int]]:
    """(nonterminal, levels left) of every element a complete derivation can hold, fewest
    levels first: the order in which each pair's values need only pairs already built."""
    def children(frag, budget):
        return [(s, budget) for s in [n.symbol for n in frag.nodes] + [e.symbol for e in frag.edges]
                if not grammar.is_terminal(s)]

    todo = children(grammar.start, grammar.max_depth)
    seen = set(todo)
    while todo:
        s, b = todo.pop()
        for r in grammar.rules_for(s):
            if r.fragment is not None and grammar.rule_fits(r, b):
                for pair in children(r.fragment, b - 1):
                    if pair not in seen:
                        seen.add(pair)
                        todo.append(pair)
    return sorted(seen, key=lambda pair: (pair[1], pair[0]))


def check_ambiguity(grammar) -> Ambiguity:
    """Decide whether ``grammar`` (with a max_depth) gives some design two derivations."""
    exact, shapes = _Values(grammar, False), _Values(grammar, True)
    pairs = reached_pairs(grammar)
    repeated = None  # a nonterminal with a value of two derivations: a proof
    for s, b in pairs:  # bottom-up, so no call recurses through the levels
        values = exact.symbol(s, b)
        if repeated is None and values is not None and any(n > 1 for n in values.values()):
            repeated = f"two derivations of '{s}' give the same subtree"
        shapes.symbol(s, b)
    top = exact.fragment(grammar.start, grammar.max_depth)
    if top is not None:  # every design enumerated as a value: the answer and the count are exact
        designs = len(top)
        if designs == sum(top.values()):
            return Ambiguity("unambiguous", designs)
        return Ambiguity("ambiguous", designs, repeated or "two derivations of the start graph give the same robot")
    if repeated:
        return Ambiguity("ambiguous", None, repeated)
    checker = _Structure(grammar, exact, shapes)
    for s, b in pairs:
        checker.symbol_doubt(s, b)
        if checker.ambiguous:
            return Ambiguity("ambiguous", None, checker.ambiguous)
    doubt = checker.fragment_doubt(grammar.start, grammar.max_depth, "the start graph")
    if doubt:
        return Ambiguity("unknown", None, doubt)
    return Ambiguity("unambiguous", grammar.count())


class _Structure:
    """One-to-one-ness of rules too large to enumerate, from their fragments' structure."""

    def __init__(self, grammar, exact: _Values, shapes: _Values):
        self.g, self.exact, self.shapes = grammar, exact, shapes
        self.memo: dict[tuple, str | None] = {}
        self.root_keys = self._root_keys()
        self.ambiguous: str | None = None  # two rules found to meet
    def edge_keys(self, e) -> set:
        """(mount, mirror, joint) an edge can end up as: edges whose sets are disjoint never swap."""
        joints = {e.symbol} if self.g.is_terminal(e.symbol) else {r.joint for r in self.g.rules_for(e.symbol)}
        return {(e.mount, e.mirror, j) for j in joints}

    def _root_keys(self) -> dict[str, set]:
        """edge_keys of the edges a node symbol's expansion can put on its root."""
        keys = {s: set() for s in self.g.node_symbols}
        changed = True
        while changed:
            changed = False
            for r in self.g.rules:
                if r.fragment is None:
                    continue
                root = r.fragment.root
                new = set().union(*(self.edge_keys(e) for e in r.fragment.children(root)))
                new |= keys.get(r.fragment.node(root).symbol, set())
                if not new <= keys[r.lhs]:
                    keys[r.lhs] |= new
                    changed = True
        return keys

    def symbol_doubt(self, s: str, budget: int) -> str | None:
        """None if the derivations of ``s`` within ``budget`` give distinct values, else why not known."""
        if budget < 1 or self.exact.symbol(s, budget) is not None:
            return None  # enumerated: a repeated value would have set exact.ambiguous
        key = (s, budget)
        if key not in self.memo:
            rules = [r for r in self.g.rules_for(s) if self.g.rule_fits(r, budget)]
            doubt = None
            for r in rules:
                doubt = doubt or (self.fragment_doubt(r.fragment, budget - 1, f"rule '{r.name}'") if r.fragment else None)
            for a, b in itertools.combinations(rules, 2):
                doubt = doubt or self.overlap_doubt(a, b, budget)
            self.memo[key] = doubt
        return self.memo[key]

    def fragment_doubt(self, frag, budget: int, where: str) -> str | None:
        if self.exact.fragment(frag, budget) is not None:
            return None
        for n in frag.nodes:
            keys = [self.root_keys.get(n.symbol, set())] + [self.edge_keys(e) for e in frag.children(n.id)]
            if any(a & b for a, b in itertools.combinations(keys, 2)):
                return (f"{where}: children of node '{n.id}' can share a mount and joint, so their order may be all that "
                        "tells two derivations apart, and there are too many designs to enumerate")
            for sym in [n.symbol] + [e.symbol for e in frag.children(n.id)]:
                if not self.g.is_terminal(sym):
                    doubt = self.symbol_doubt(sym, budget)
                    if doubt:
                        return doubt
        return None

    def overlap_doubt(self, a, b, budget: int) -> str | None:
        """None if rules ``a`` and ``b`` (of one nonterminal) can never give the same value."""
        for values in (self.exact, self.shapes):
            va, vb = values.rule(a, budget), values.rule(b, budget)
            if va is not None and vb is not None:
                if not va.keys() & vb.keys():
                    return None
                if values is self.exact:
                    self.ambiguous = f"rules '{a.name}' and '{b.name}' of '{a.lhs}' can give the same subtree"
                    return None
        sa, sb = self.rule_roots(a), self.rule_roots(b)
        if sa is not None and sb is not None and not sa & sb:
            return None  # the roots differ in part or in which mounts they fill
        return (f"rules '{a.name}' and '{b.name}' of '{a.lhs}' have too many designs to compare and could give the "
                "same subtree")

    def rule_roots(self, r) -> frozenset | None:
        """(part, sorted mounts filled) a node rule's root can end up as, at any depth (None: unknown)."""
        if r.fragment is None:
            return None
        root = r.fragment.node(r.fragment.root).symbol
        if not self.g.is_terminal(root) and root not in self.roots:
            return None
        return self.rule_roots_in(r, self.roots)

    @cached_property
    def roots(self) -> dict[str, frozenset]:
        """rule_roots of each node symbol, as a fixpoint; a symbol whose roots never settle
        (a rule that adds mounts to its own root, again and again) is left out."""
        roots: dict[str, frozenset] = {s: frozenset() for s in self.g.node_symbols}
        for _ in range(ROOT_ROUNDS):
            new = {s: frozenset().union(*(self.rule_roots_in(r, roots) for r in self.g.rules_for(s))) for s in roots}
            if new == roots:
                return roots
            roots = new
        return {}

    def rule_roots_in(self, r, roots) -> frozenset:
        root = r.fragment.node(r.fragment.root).symbol
        keys = tuple(sorted((e.mount, e.mirror) for e in r.fragment.children(r.fragment.root)))
        below = {(root, ())} if self.g.is_terminal(root) else roots[root]
        return frozenset((p, tuple(sorted(own + keys))) for p, own in below)
