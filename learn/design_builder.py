"""Design objects of sampled derivations, built on the host: the co-optimiser's resample pipeline.

The design distribution (learn/design_dist.py) samples derivations as tensors on its device.
Turning them into :class:`Design` objects is host work: each derivation's choices are replayed
with ``PartialDesign.apply``, and the design of each new derivation tree is built, in the
worker processes of a :class:`nlimb.workers.HostPool` where given one, and packed there for
the engine. :class:`DesignBuilder` caches the designs by choice sequence and by derivation
tree, so another expansion order of a design already built costs a replay only.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from typing import Callable, Iterable

import torch

from ..grammar.derivation import designs_from_choices, replay_choices
from ..workers import HostPool
from .design_dist import DerivationBatch, DesignDistribution

__all__ = ["DesignBuilder", "build_and_pack"]


def build_and_pack(choices, grammar, pack: Callable | None) -> tuple[list, object]:
    """The designs of ``choices`` (see ``designs_from_choices``) and ``pack`` of them (None
    without one), in one worker call (module level, for :class:`nlimb.workers.HostPool`)."""
    designs = designs_from_choices(choices, grammar)
    return designs, None if pack is None else pack(designs)


class _LRU(OrderedDict):
    def __init__(self, size):
        super().__init__()
        self.size = size

    def get(self, key, default=None):
        if key in self:
            self.move_to_end(key)
            return self[key]
        return default

    def put(self, key, value):
        self[key] = value
        self.move_to_end(key)
        while len(self) > self.size:
            self.popitem(last=False)


class DesignBuilder:
    """Builds and caches the :class:`Design` objects of a grammar's derivations.

    >>> dist = DesignDistribution(load_grammar("hexapod"))
    >>> builder = DesignBuilder(dist.grammar)
    >>> designs = builder.designs(dist.sample(2048, generator=torch.Generator().manual_seed(0)))
    """

    def __init__(self, grammar, cache_size: int = 200_000, host_pool: HostPool | None = None):
        self.grammar = grammar
        self.host_pool = host_pool or HostPool(0)  # builds designs off the main process where given workers
        self._by_choices = _LRU(cache_size)  # Design objects by choice sequence
        self._by_tree = _LRU(cache_size)  # and by derivation tree
        self._cache_lock = threading.Lock()

    def designs(self, records: DerivationBatch | Iterable) -> list:
        """:class:`Design` objects of the sampled derivations (replayed on the host, cached).

        The same choice sequence, or another expansion order of the same derivation tree, gives
        the same Design object.
        """
        return self.designs_packed(records)[0]

    def designs_packed(self, records: DerivationBatch | Iterable, pack: Callable | None = None) -> tuple[list, list]:
        """``(designs(records), packed)``: ``packed`` holds ``pack(chunk)`` of each chunk of the
        designs built anew, run by the worker that built them (so their morphologies are not
        sent back to a worker to be packed), e.g. an env's :attr:`~nlimb.engine.env.VecEnv.packer`."""
        choices = records.choices() if isinstance(records, DerivationBatch) else list(records)
        # The co-optimiser builds the next designs on a background thread (learn/coopt.py); the
        # caches are not safe to share with another caller meanwhile.
        with self._cache_lock:
            return self._designs_packed(choices, pack)

    def _designs_packed(self, choices: list, pack: Callable | None) -> tuple[list, list]:
        found = {key: self._by_choices.get(key) for key in choices}
        todo = [key for key, d in found.items() if d is None]
        # Replaying choices is cheap, building their Design is not: replay here to find trees
        # already built under another expansion order, and build only new ones. Each chunk goes
        # to the workers once replayed, so replaying overlaps building.
        tasks = self.host_pool.stream(build_and_pack, self.grammar, pack, total=len(todo))
        tree_of, by_tree, submitted = {}, {}, []
        for start in range(0, len(todo), tasks.chunk):
            new = []
            for key in todo[start : start + tasks.chunk]:
                tree = tree_of[key] = tuple(sorted(replay_choices(self.grammar, key).derivation))
                if tree not in by_tree:
                    by_tree[tree] = self._by_tree.get(tree)
                    if by_tree[tree] is None:
                        new.append(key)
            if new:
                tasks.submit(new)
                submitted.append([tree_of[key] for key in new])
        packed = []
        for trees, (built, rows) in zip(submitted, tasks.results()):
            if rows is not None:
                packed.append(rows)
            for tree, d in zip(trees, built):
                by_tree[tree] = d
                self._by_tree.put(tree, d)
        for key, tree in tree_of.items():
            found[key] = by_tree[tree]
            self._by_choices.put(key, found[key])
        return [found[key] for key in choices], packed

    # ---- designs of the distribution ----------------------------------------------------------
    def sample_designs(self, dist: DesignDistribution, num: int, generator: torch.Generator | None = None):
        """``(designs, records)``: ``num`` designs sampled from ``dist`` and their derivation records."""
        records = dist.sample(num, generator)
        return self.designs(records), records

    @torch.no_grad()
    def most_likely_design(self, dist: DesignDistribution):
        """Greedy decoding: the most likely (position, rule) pair at every step.

        Returns ``(design, log_prob)`` with the greedy derivation's log-probability. This is the
        mode of each step, not necessarily the most probable design (that would need a search
        over all orders); with ``order="first"`` the log-prob is the design's.
        """
        rec = dist.sample(1, greedy=True)
        return self.designs(rec)[0], float(rec.log_prob[0])

    @torch.no_grad()
    def top_designs(self, dist: DesignDistribution, k: int, num_samples: int = 4096,
                    generator: torch.Generator | None = None):
        """Sampling-based estimate of the ``k`` most probable designs of ``dist``.

        Samples ``num_samples`` designs and ranks the distinct ones by frequency. Returns a list of
        ``(design, probability, count)``: with ``order="first"`` the probability is exact (the
        derivation's); with ``order="any"`` it is the frequency ``count / num_samples``, an
        unbiased estimate of the design's probability (summed over expansion orders) with
        standard error ``sqrt(p (1 - p) / num_samples)``. Meaningful once the distribution has
        concentrated; at initialisation almost every sample is distinct.
        """
        designs, rec = self.sample_designs(dist, num_samples, generator)
        counts, logp = {}, {}
        lp = rec.log_prob.tolist()
        for d, l in zip(designs, lp):
            counts[d.id] = counts.get(d.id, 0) + 1
            logp[d.id] = l
        first = {}
        for d in designs:
            first.setdefault(d.id, d)
        exact = dist.config.order == "first"
        ranked = sorted(first, key=lambda i: (-(logp[i] if exact else counts[i]), i))[:k]
        return [(first[i], math.exp(logp[i]) if exact else counts[i] / num_samples, counts[i]) for i in ranked]
