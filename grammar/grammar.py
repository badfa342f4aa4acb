"""Context-free graph grammars (N, T, R, S) over robot parts and joints.

A grammar file (TOML) names a part library (the terminals), declares its nonterminal node and
edge symbols, a start graph, and rules:

- a *node rule* replaces a nonterminal node by a tree fragment ``{root, nodes, edges}``; the
  replaced node's parent edge attaches to the fragment's root, and so do its child edges (after
  the fragment's own edges, so the order of the tree never depends on the order of expansion);
- an *edge rule* replaces a nonterminal edge symbol by one library joint.

Edges carry a ``mount`` (a frame on the parent part) and may be ``mirror = true``: the child
subtree then exists twice on the robot, the second copy reflected in the parent's x-z plane.
The derivation holds it once, so mirrored legs always match and count as one choice.

A grammar that can recurse declares ``[grammar] max_depth`` (the depth of the derivation tree);
counting, sampling and the engine's padding then stay finite.
"""

from __future__ import annotations

import bisect
import hashlib
import itertools
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Callable

import numpy as np

from .ambiguity import Ambiguity, check_ambiguity
from .errors import GrammarError
from .library import Joint, Library, Part, _Reader, load_library, read_toml

ASSETS = Path(__file__).resolve().parent.parent / "assets"
NODE, EDGE, PART, JOINT = "node", "edge", "part", "joint"
# A sampled design stops with an error beyond this many elements (nodes and edges): far past any
# robot the engine could pad a batch to, and shallow enough for the recursive tree walks (a
# chain of 512 bodies stays under Python's recursion limit).
MAX_DESIGN_ELEMENTS = 1024
# Counting stops beyond 2**MAX_COUNT_BITS derivations (about 10**315,000): past that a deeper
# max_depth only makes the big-integer arithmetic run for hours.
MAX_COUNT_BITS = 2**20
MIRROR_PLANE_TOLERANCE = 1e-6  # m: a mount closer than this to y = 0 is on the mirror plane


@dataclass(frozen=True)
class FragmentNode:
    id: str
    symbol: str


@dataclass(frozen=True)
class FragmentEdge:
    parent: str
    child: str
    symbol: str
    mount: str
    mirror: bool = False

    @property
    def id(self) -> str:
        return f"{self.parent}>{self.child}"


@dataclass(frozen=True)
class Fragment:
    """A tree of symbols: what a node rule produces, and the start graph."""

    root: str
    nodes: tuple[FragmentNode, ...]
    edges: tuple[FragmentEdge, ...]

    def node(self, node_id: str) -> FragmentNode:
        return next(n for n in self.nodes if n.id == node_id)

    def children(self, node_id: str) -> list[FragmentEdge]:
        return [e for e in self.edges if e.parent == node_id]

    def weights(self) -> dict[str, int]:
        """How many physical copies of each node the fragment makes (x2 per mirror edge above it)."""
        out = {self.root: 1}
        stack = [self.root]
        while stack:
            nid = stack.pop()
            for e in self.children(nid):
                out[e.child] = out[nid] * (2 if e.mirror else 1)
                stack.append(e.child)
        return out


@dataclass(frozen=True)
class Rule:
    """A production rule. ``id`` is its fixed integer id within the grammar."""

    id: int
    name: str
    lhs: str
    fragment: Fragment | None = None  # node rules
    joint: str | None = None  # edge rules

    @property
    def is_edge_rule(self) -> bool:
        return self.joint is not None

    def child_symbols(self) -> list[str]:
        if self.fragment is None:
            return [self.joint]
        return [n.symbol for n in self.fragment.nodes] + [e.symbol for e in self.fragment.edges]


@dataclass(frozen=True)
class Sizes:
    """Largest (or smallest) design sizes: rigid bodies, joints, hinge DOFs and capsule geoms."""

    bodies: int
    joints: int
    dofs: int
    geoms: int


class Grammar:
    """A validated graph grammar over a part library. Build with :func:`load_grammar`."""

    def __init__(self, *, name, library: Library, node_symbols, edge_symbols, start: Fragment, rules, max_depth, path, text):
        self.name = name
        self.library = library
        self.node_symbols: tuple[str, ...] = tuple(node_symbols)
        self.edge_symbols: tuple[str, ...] = tuple(edge_symbols)
        self.start: Fragment = start
        self.rules: tuple[Rule, ...] = tuple(rules)
        self.path = path
        self.fingerprint = hashlib.sha256(text.encode()).hexdigest()[:16]
        used = []
        for frag in [start] + [r.fragment for r in self.rules if r.fragment]:
            used += [n.symbol for n in frag.nodes] + [e.symbol for e in frag.edges]
        used += [r.joint for r in self.rules if r.joint]
        terminals = [s for s in dict.fromkeys(used) if s in library.parts or s in library.joints]
        #: every symbol, with a fixed integer id: nonterminal nodes, nonterminal edges, terminals
        self.symbols: tuple[str, ...] = self.node_symbols + self.edge_symbols + tuple(terminals)
        self.symbol_id = {s: i for i, s in enumerate(self.symbols)}
        self.rule_by_name = {r.name: r for r in self.rules}
        self._kind = {**{p: PART for p in library.parts}, **{j: JOINT for j in library.joints},
                      **{s: NODE for s in self.node_symbols}, **{s: EDGE for s in self.edge_symbols}}
        self._terminals = frozenset(library.parts) | frozenset(library.joints)
        self._rules_for = {s: tuple(r for r in self.rules if r.lhs == s) for s in self.nonterminals}
        self._validate_semantics()
        self.recursive = self._find_cycle() is not None
        if self.recursive and max_depth is None:
            self.max_depth = None
        else:
            self.max_depth = max_depth if max_depth is not None else self._natural_depth()
        # A depth below every derivation's would leave count 0 and sampling with no options.
        if max_depth is not None and self._min_start_levels() > max_depth:
            self._fail(
                f"no design fits in max_depth {max_depth}: the shortest derivation needs {self._min_start_levels()} levels",
                "[grammar]",
                "max_depth",
            )

    # ---- symbols --------------------------------------------------------------------------
    @property
    def nonterminals(self) -> tuple[str, ...]:
        return self.node_symbols + self.edge_symbols

    def kind(self, symbol: str) -> str | None:
        return self._kind.get(symbol)

    def is_terminal(self, symbol: str) -> bool:
        return symbol in self._terminals

    def rules_for(self, symbol: str) -> tuple[Rule, ...]:
        return self._rules_for.get(symbol, ())

    def part(self, name: str) -> Part:
        return self.library.parts[name]

    def joint(self, name: str) -> Joint:
        return self.library.joints[name]

    # ---- validation that needs the whole grammar ------------------------------------------
    def _fail(self, message, where=None, field=None):
        raise GrammarError(message, file=self.path, where=where, field=field)

    def _declared_in(self, symbol: str) -> str:
        """The [symbols] field that declares a nonterminal, for error messages."""
        return "nodes" if symbol in self.node_symbols else "edges"

    def _validate_semantics(self):
        for s in self.nonterminals:
            if not self._rules_for[s]:
                self._fail(f"nonterminal '{s}' has no rule", "[symbols]", self._declared_in(s))
        reachable = set()
        stack = [n.symbol for n in self.start.nodes] + [e.symbol for e in self.start.edges]
        while stack:
            s = stack.pop()
            if s in reachable or self.is_terminal(s):
                continue
            reachable.add(s)
            for r in self.rules_for(s):
                stack += r.child_symbols()
        for s in self.nonterminals:
            if s not in reachable:
                self._fail(f"nonterminal '{s}' cannot be reached from the start graph", "[symbols]", self._declared_in(s))
        productive = set()
        changed = True
        while changed:
            changed = False
            for s in self.nonterminals:
                if s not in productive and any(
                    all(self.is_terminal(c) or c in productive for c in r.child_symbols()) for r in self.rules_for(s)
                ):
                    productive.add(s)
                    changed = True
        # Name every unproductive symbol: the first one alone is often just a victim (START).
        stuck = [s for s in self.nonterminals if s not in productive]
        if stuck:
            self._fail(
                f"no finite derivation for {', '.join(repr(s) for s in stuck)}: every rule for them "
                "leads to a symbol that never completes",
                "[symbols]",
                self._declared_in(stuck[0]),
            )
        self._check_mounts()

    def _root_parts(self) -> dict[str, set[str]]:
        """For each node symbol, the library parts its expansion's root can end up as."""
        roots = {s: set() for s in self.node_symbols}
        roots.update({p: {p} for p in self.library.parts})
        changed = True
        while changed:
            changed = False
            for r in self.rules:
                if r.fragment is None:
                    continue
                new = roots[r.fragment.node(r.fragment.root).symbol] - roots[r.lhs]
                if new:
                    roots[r.lhs] |= new
                    changed = True
        return roots

    def _check_mounts(self):
        roots = self._root_parts()
        frags = [("start graph", self.start)] + [(f"rule '{r.name}'", r.fragment) for r in self.rules if r.fragment]
        for where, frag in frags:
            for e in frag.edges:
                for p in sorted(roots[frag.node(e.parent).symbol]):
                    if e.mount not in self.library.parts[p].mounts:
                        known = ", ".join(sorted(self.library.parts[p].mounts)) or "none"
                        self._fail(
                            f"edge {e.id} uses mount '{e.mount}', but its parent can become part '{p}', "
                            f"which has no such mount (its mounts: {known})",
                            where,
                            "mount",
                        )
                    # The copy is reflected in the parent's x-z plane: from a mount on that plane
                    # both copies start at the same point, two bodies in one place.
                    if e.mirror and abs(self.library.parts[p].mounts[e.mount].pos[1]) < MIRROR_PLANE_TOLERANCE:
                        self._fail(
                            f"edge {e.id} is mirrored, but mount '{e.mount}' of part '{p}' lies on the mirror plane "
                            "(y = 0), so both copies would be in the same place; mirror only from off-plane mounts",
                            where,
                            "mirror",
                        )

    def _find_cycle(self) -> list[str] | None:
        graph = {s: {c for r in self.rules_for(s) for c in r.child_symbols() if not self.is_terminal(c)} for s in self.nonterminals}
        state = {}

        def visit(s, trail):
            state[s] = 1
            for c in graph[s]:
                if state.get(c) == 1:
                    return trail + [c]
                if c not in state:
                    found = visit(c, trail + [c])
                    if found:
                        return found
            state[s] = 2
            return None

        for s in self.nonterminals:
            if s not in state:
                found = visit(s, [s])
                if found:
                    return found
        return None

    def _natural_depth(self) -> int:
        depth = {}

        def d(s):
            if self.is_terminal(s):
                return 0
            if s not in depth:
                depth[s] = 1 + max(max((d(c) for c in r.child_symbols()), default=0) for r in self.rules_for(s))
            return depth[s]

        return max(d(s) for s in [n.symbol for n in self.start.nodes] + [e.symbol for e in self.start.edges])

    @cached_property
    def growth_rate(self) -> float:
        """Mean nonterminals made per nonterminal expanded when every rule is picked uniformly
        (the spectral radius of the branching process's mean matrix). Below 1, a derivation
        of "rules" sampling ends with probability 1 in a size with an exponential tail; at 1
        or above, with no max_depth, it may never end."""
        index = {s: i for i, s in enumerate(self.nonterminals)}
        mean = np.zeros((len(index), len(index)))
        for s in self.nonterminals:
            rules = self.rules_for(s)
            for r in rules:
                for c in r.child_symbols():
                    if c in index:
                        mean[index[s], index[c]] += 1 / len(rules)
        return float(np.max(np.abs(np.linalg.eigvals(mean)))) if len(index) else 0.0

    # ---- counting -------------------------------------------------------------------------
    @cached_property
    def _counts(self) -> list[dict[str, int]]:
        """_counts[b][s]: derivations of nonterminal s that fit in b levels (s itself uses one)."""
        table = [{s: 0 for s in self.nonterminals}]
        for b in range(1, (self.max_depth or 0) + 1):
            prev = table[-1]
            table.append({s: sum(self._rule_count(r, prev) for r in self.rules_for(s)) for s in self.nonterminals})
            if max(table[-1].values()).bit_length() > MAX_COUNT_BITS:
                self._fail(f"more than 2**{MAX_COUNT_BITS} derivations fit in {b} of max_depth {self.max_depth} levels, "
                           "too many to count or to sample uniformly; lower max_depth", "[grammar]", "max_depth")
        return table

    def _rule_count(self, rule: Rule, child_counts: dict[str, int]) -> int:
        n = 1
        for c in rule.child_symbols():
            if not self.is_terminal(c):
                n *= child_counts[c]
        return n

    def count(self) -> int | float:
        """Exact number of derivation trees, by dynamic programming: the number of designs when
        the grammar is unambiguous (see :attr:`ambiguity`).

        A recursive grammar without ``max_depth`` has infinitely many: ``math.inf``. With
        ``max_depth`` the count is of designs whose derivation tree is at most that deep.
        """
        if self.max_depth is None:
            return math.inf
        top = self._counts[self.max_depth]
        n = 1
        for s in [n.symbol for n in self.start.nodes] + [e.symbol for e in self.start.edges]:
            if not self.is_terminal(s):
                n *= top[s]
        return n

    @cached_property
    def ambiguity(self) -> Ambiguity:
        """Whether some design has two derivations, and the exact number of designs where known
        (:mod:`.ambiguity`). Needs ``max_depth`` (or a grammar that does not recurse)."""
        if self.max_depth is None:
            raise GrammarError("a recursive grammar without [grammar] max_depth has infinitely many designs", file=self.path)
        return check_ambiguity(self)

    def rule_count(self, rule: Rule, budget: int) -> int:
        """Completions of ``rule`` applied with ``budget`` levels left (the rule uses one)."""
        if budget < 1:
            return 0
        return self._rule_count(rule, self._counts[budget - 1])

    @cached_property
    def _min_levels(self) -> dict[str, int]:
        """Fewest derivation levels that complete each nonterminal."""
        best = {s: math.inf for s in self.nonterminals}
        changed = True
        while changed:
            changed = False
            for s in self.nonterminals:
                for r in self.rules_for(s):
                    need = 1 + max((best[c] for c in r.child_symbols() if not self.is_terminal(c)), default=0)
                    if need < best[s]:
                        best[s] = need
                        changed = True
        return best

    def _min_start_levels(self) -> int:
        symbols = [n.symbol for n in self.start.nodes] + [e.symbol for e in self.start.edges]
        return max((self._min_levels[s] for s in symbols if not self.is_terminal(s)), default=0)

    def rule_fits(self, rule: Rule, budget: int | None) -> bool:
        """Whether ``rule`` can still be completed with ``budget`` levels left (None: unbounded)."""
        return budget is None or self._rule_need[rule.id] <= budget

    @cached_property
    def _rule_need(self) -> list[int]:
        """Fewest levels each rule needs to complete, itself included."""
        return [1 + max((self._min_levels[c] for c in r.child_symbols() if not self.is_terminal(c)), default=0) for r in self.rules]

    # ---- sizes ----------------------------------------------------------------------------
    def extreme_total(self, part_value: Callable[[Part], int], joint_value: Callable[[Joint], int], largest: bool = True) -> int:
        """Largest (or smallest) sum over a design's physical parts and joints, mirrors counted twice."""
        if self.max_depth is None:
            raise GrammarError(
                "the grammar can recurse, so its designs have no largest size; set [grammar] max_depth", file=self.path
            )
        pick = max if largest else min
        value = {p: part_value(self.library.parts[p]) for p in self.library.parts}
        value.update({j: joint_value(self.library.joints[j]) for j in self.library.joints})

        def frag_total(frag: Fragment, table) -> float:
            w = frag.weights()
            total = sum(w[n.id] * table[n.symbol] for n in frag.nodes)
            return total + sum(w[e.child] * table[e.symbol] for e in frag.edges)

        table = {**value, **{s: -math.inf if largest else math.inf for s in self.nonterminals}}
        for _ in range(self.max_depth):
            new = dict(table)
            for s in self.nonterminals:
                options = [table[r.joint] if r.joint else frag_total(r.fragment, table) for r in self.rules_for(s)]
                new[s] = pick(options)
            table = new
        return int(frag_total(self.start, table))

    @cached_property
    def max_sizes(self) -> Sizes:
        """The largest design's rigid bodies, joints, DOFs and geoms: the engine pads to these."""
        return self._sizes(True)

    @cached_property
    def min_sizes(self) -> Sizes:
        return self._sizes(False)

    def _sizes(self, largest: bool) -> Sizes:
        return Sizes(
            bodies=self.extreme_total(lambda p: 1, lambda j: 0, largest),
            joints=self.extreme_total(lambda p: 0, lambda j: 1, largest),
            dofs=self.extreme_total(lambda p: 0, lambda j: len(j.hinges), largest),
            geoms=self.extreme_total(lambda p: len(p.geoms), lambda j: 0, largest),
        )

    # ---- derivations ----------------------------------------------------------------------
    def start_design(self):
        """A partial design holding only the start graph."""
        from .derivation import PartialDesign

        return PartialDesign(self)

    def sample(self, seed: int | None = None, *, mode: str = "rules", rng: np.random.Generator | None = None):
        """Sample a complete design, reproducibly from ``seed`` (or from ``rng``).

        ``mode="rules"``: each nonterminal picks uniformly among its rules (the initial design
        distribution). ``mode="uniform"``: uniform over complete designs, weighting each rule by
        the number of designs it leads to.
        """
        if mode not in ("rules", "uniform"):
            raise ValueError(f"unknown sampling mode '{mode}' (expected 'rules' or 'uniform')")
        if mode == "uniform" and self.max_depth is None:
            raise GrammarError("uniform sampling over designs needs a finite count; set [grammar] max_depth", file=self.path)
        if mode == "uniform" and self.ambiguity.status == "ambiguous":
            # Uniform over derivations would favour the designs that have several.
            raise GrammarError(f"the grammar is ambiguous ({self.ambiguity.reason}), so uniform sampling over derivations "
                               "is not uniform over designs; use mode 'rules' or make each design derivable one way",
                               file=self.path)
        if self.max_depth is None and self.growth_rate >= 1:
            self._fail(f"the grammar recurses with no max_depth and its rules make on average {self.growth_rate:.2f} "
                       "nonterminals per nonterminal they expand, so a sampled design may never finish; set max_depth",
                       "[grammar]", "max_depth")
        rng = rng if rng is not None else np.random.default_rng(seed)
        pd = self.start_design()
        while not pd.is_complete():
            if len(pd.elements()) > MAX_DESIGN_ELEMENTS:
                self._fail(f"a sampled design grew past {MAX_DESIGN_ELEMENTS} elements; set or lower max_depth",
                           "[grammar]", "max_depth")
            index, options = pd.expansions()[0]
            if mode == "uniform":
                budget = pd.budget(index)
                choice = options[weighted_choice(rng, [self.rule_count(self.rules[r], budget) for r in options])]
            else:
                choice = options[int(rng.integers(len(options)))]
            pd.apply(index, choice)
        return pd.to_design()

    def enumerate(self):
        """Every complete design, depth first (for small grammars and tests)."""
        if self.max_depth is None:
            raise GrammarError("a recursive grammar has infinitely many designs; set [grammar] max_depth", file=self.path)

        def walk(pd):
            if pd.is_complete():
                yield pd.to_design()
                return
            index, options = pd.expansions()[0]
            for r in options:
                nxt = pd.copy()
                nxt.apply(index, r)
                yield from walk(nxt)

        yield from walk(self.start_design())

    def __repr__(self):
        return f"Grammar({self.name!r}, {len(self.rules)} rules, {len(self.symbols)} symbols)"


def weighted_choice(rng: np.random.Generator, weights: list[int]) -> int:
    """An index drawn with probability ``weights[i] / sum(weights)``, exactly for integer weights
    of any size (design counts pass float range long before they stop fitting in memory)."""
    total = sum(weights)
    if total < 2**53:  # exact in float64: numpy's own draw, the one earlier versions made
        return int(rng.choice(len(weights), p=np.asarray(weights, dtype=float) / total))
    bits = total.bit_length()
    while True:  # a uniform integer in [0, total): rejection from `bits` random bits
        words = rng.integers(0, 2**32, size=-(-bits // 32), dtype=np.uint64)
        r = int.from_bytes(words.astype("<u4").tobytes(), "little") >> (32 * len(words) - bits)
        if r < total:
            break
    return bisect.bisect_right(list(itertools.accumulate(weights)), r)


# ---- loading ------------------------------------------------------------------------------
def _parse_fragment(rd: _Reader, data: dict, where: str, kinds: Callable[[str], str | None]) -> Fragment:
    rd.unknown_keys(data, ("name", "lhs", "root", "nodes", "edges"), where)
    nodes_raw = data.get("nodes")
    if not isinstance(nodes_raw, list) or not nodes_raw:
        rd.fail("must be a non-empty list of {id, symbol} tables", where, "nodes")
    nodes = []
    for k, n in enumerate(nodes_raw):
        if not isinstance(n, dict):
            rd.fail(f"entry {k} must be a table {{id, symbol}}", where, "nodes")
        rd.unknown_keys(n, ("id", "symbol"), f"{where} node {k}")
        node = FragmentNode(rd.string(n, "id", where), rd.string(n, "symbol", where))
        # Element paths join ids with '/' (and edges as 'parent>child'): such ids could collide.
        if any(c in node.id for c in "/>"):
            rd.fail(f"node id '{node.id}' must not contain '/' or '>'", where, "id")
        kind = kinds(node.symbol)
        if kind is None:
            rd.fail(f"unknown symbol '{node.symbol}' (not a declared nonterminal or a library part)", where, "nodes")
        if kind not in (NODE, PART):
            rd.fail(f"'{node.symbol}' is a {kind} symbol and cannot be a node", where, "nodes")
        nodes.append(node)
    ids = [n.id for n in nodes]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        rd.fail(f"duplicate node id(s) {', '.join(dup)}", where, "nodes")
    root = rd.string(data, "root", where, default=ids[0] if len(ids) == 1 else None)
    if root not in ids:
        rd.fail(f"root '{root}' is not one of the nodes ({', '.join(ids)})", where, "root")
    edges = []
    for k, e in enumerate(data.get("edges", [])):
        ewhere = f"{where} edge {k}"
        if not isinstance(e, dict):
            rd.fail("must be a table {parent, child, symbol, mount}", ewhere)
        rd.unknown_keys(e, ("parent", "child", "symbol", "mount", "mirror"), ewhere)
        mirror = e.get("mirror", False)
        if not isinstance(mirror, bool):
            rd.fail("must be true or false", ewhere, "mirror")
        edge = FragmentEdge(
            rd.string(e, "parent", ewhere), rd.string(e, "child", ewhere), rd.string(e, "symbol", ewhere),
            rd.string(e, "mount", ewhere), mirror,
        )
        for end in ("parent", "child"):
            if getattr(edge, end) not in ids:
                rd.fail(f"'{getattr(edge, end)}' is not one of the nodes ({', '.join(ids)})", ewhere, end)
        kind = kinds(edge.symbol)
        if kind is None:
            rd.fail(f"unknown symbol '{edge.symbol}' (not a declared edge nonterminal or a library joint)", ewhere, "symbol")
        if kind not in (EDGE, JOINT):
            rd.fail(f"'{edge.symbol}' is a {kind} symbol and cannot be an edge", ewhere, "symbol")
        edges.append(edge)
    parents = {}
    for e in edges:
        if e.child == root:
            rd.fail(f"edge {e.id} points into the root '{root}'; the fragment must be a tree hanging from its root", where, "edges")
        if e.child in parents:
            rd.fail(f"node '{e.child}' has two parent edges; the fragment must be a tree", where, "edges")
        parents[e.child] = e.parent
    for nid in ids:
        seen, cur = set(), nid
        while cur != root:
            if cur not in parents:
                rd.fail(f"node '{nid}' is not connected to the root '{root}'", where, "edges")
            if cur in seen:
                rd.fail(f"the edges around node '{nid}' form a cycle", where, "edges")
            seen.add(cur)
            cur = parents[cur]
    return Fragment(root, tuple(nodes), tuple(edges))


def _resolve(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix == "" and not p.exists():
        builtin = ASSETS / f"{p.name}.toml"
        if builtin.exists():
            return builtin
        known = sorted(f.stem for f in ASSETS.glob("*.toml") if f.stem != "parts")
        raise GrammarError(f"no grammar named '{name_or_path}' (built in: {', '.join(known)}; or give a .toml path)")
    return p


def load_grammar(name_or_path: str | Path) -> Grammar:
    """Load and validate a grammar: a built-in name (``"hexapod"``) or a path to a TOML file."""
    path = _resolve(name_or_path)
    data = read_toml(path)
    rd = _Reader(str(path))
    rd.unknown_keys(data, ("grammar", "symbols", "start", "rule"), "top level")
    head = rd.table(data, "grammar")
    rd.unknown_keys(head, ("name", "library", "start", "max_depth"), "[grammar]")
    name = rd.string(head, "name", "[grammar]")
    lib_ref = rd.string(head, "library", "[grammar]")
    lib_path = (path.parent / lib_ref) if not Path(lib_ref).is_absolute() else Path(lib_ref)
    if not lib_path.exists() and (ASSETS / lib_ref).exists():
        lib_path = ASSETS / lib_ref
    if not lib_path.exists():
        rd.fail(f"library file '{lib_ref}' not found (looked in {path.parent})", "[grammar]", "library")
    library = load_library(lib_path)
    max_depth = head.get("max_depth")
    if max_depth is not None and (isinstance(max_depth, bool) or not isinstance(max_depth, int)
                                  or not 1 <= max_depth <= MAX_DESIGN_ELEMENTS):
        # Deeper derivations make designs of more elements than a sampled design may have.
        rd.fail(f"must be an integer from 1 to {MAX_DESIGN_ELEMENTS}, got {max_depth!r}", "[grammar]", "max_depth")

    syms = rd.table(data, "symbols")
    rd.unknown_keys(syms, ("nodes", "edges"), "[symbols]")
    declared = {}
    for key, kind in (("nodes", NODE), ("edges", EDGE)):
        values = syms.get(key, [])
        if not isinstance(values, list) or not all(isinstance(v, str) and v for v in values):
            rd.fail("must be a list of symbol names", "[symbols]", key)
        for v in values:
            if v in declared:
                rd.fail(f"symbol '{v}' is declared twice", "[symbols]", key)
            if v in library.parts or v in library.joints:
                rd.fail(f"symbol '{v}' is also a library part or joint; nonterminals need their own names", "[symbols]", key)
            declared[v] = kind
    node_symbols = [s for s, k in declared.items() if k == NODE]
    edge_symbols = [s for s, k in declared.items() if k == EDGE]

    def kinds(s):
        if s in declared:
            return declared[s]
        if s in library.parts:
            return PART
        if s in library.joints:
            return JOINT
        return None

    if "start" in data:
        start = _parse_fragment(rd, rd.table(data, "start"), "[start]", kinds)
    else:
        s = rd.string(head, "start", "[grammar]")
        if kinds(s) is None:
            rd.fail(f"unknown start symbol '{s}'", "[grammar]", "start")
        if kinds(s) not in (NODE, PART):
            rd.fail(f"start symbol '{s}' must be a node symbol", "[grammar]", "start")
        start = Fragment(s, (FragmentNode(s, s),), ())

    rules_raw = data.get("rule", [])
    if not isinstance(rules_raw, list) or not rules_raw:
        rd.fail("the grammar has no rules; add [[rule]] tables", "top level", "rule")
    rules = []
    for k, r in enumerate(rules_raw):
        if not isinstance(r, dict):
            rd.fail("must be a table", f"rule {k}")
        rname = rd.string(r, "name", f"rule {k}")
        where = f"rule '{rname}'"
        if rname in (x.name for x in rules):
            rd.fail("duplicate rule name", where, "name")
        lhs = rd.string(r, "lhs", where)
        kind = kinds(lhs)
        if kind is None:
            rd.fail(f"unknown symbol '{lhs}' (declare it under [symbols])", where, "lhs")
        if kind in (PART, JOINT):
            rd.fail(f"'{lhs}' is a terminal (a library {kind}); only nonterminals have rules", where, "lhs")
        if kind == EDGE:
            rd.unknown_keys(r, ("name", "lhs", "joint"), where)
            joint = rd.string(r, "joint", where)
            if kinds(joint) != JOINT:
                rd.fail(f"'{joint}' is not a library joint", where, "joint")
            rules.append(Rule(len(rules), rname, lhs, joint=joint))
        else:
            if "joint" in r:
                rd.fail(f"'{lhs}' is a node symbol; only edge rules name a joint", where, "joint")
            rules.append(Rule(len(rules), rname, lhs, fragment=_parse_fragment(rd, r, where, kinds)))
    return Grammar(
        name=name, library=library, node_symbols=node_symbols, edge_symbols=edge_symbols, start=start,
        rules=rules, max_depth=max_depth, path=str(path), text=path.read_text(encoding="utf-8"),
    )
