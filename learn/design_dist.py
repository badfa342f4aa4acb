"""The N-LIMB design distribution: an autoregressive transformer over grammar expansions.

Paper IV-C and the authors' design-distribution network. A derivation state is
the partial graph flattened depth first into symbol tokens (:meth:`PartialDesign.tokens`).
Each token is embedded as

    symbol embedding + learned depth-first position embedding (+ learned parent-position
    embedding, ``parent_encoding=True``),

one ``nn.TransformerEncoder`` layer (d=64, 4 heads) with a padding mask turns them into
``h_i``, and every (token i, rule r) pair gets the logit ``<h_i, e_r>`` with ``e_r`` a learned
rule embedding -- only where rule r expands token i's symbol and still fits token i's depth
budget (``Grammar.rule_fits``). One softmax runs over all valid (position, rule) pairs of the
state. A pair is sampled, applied, and this repeats until only terminals are left.

The probability model, exactly
------------------------------
Let ``V(s)`` be the valid (position, rule) pairs of state ``s``. A *derivation* is the sequence
``(i_1, r_1), ..., (i_T, r_T)`` of sampled pairs, and

    p(derivation) = prod_t softmax_{V(s_t)}(<h_i, e_r>)[(i_t, r_t)].

Different expansion orders of the same derivation tree give the same *design*, so
``p(design) = sum over orders`` (linear extensions of the tree's parent-before-child order) of
``p(derivation)``. With ``order="first"`` the softmax is instead restricted to the first
nonterminal in depth-first order; then each design has exactly one derivation and
``p(design) = p(derivation)``. The default, ``order="any"``, is the reference's choice (one
softmax over all pairs).

*At initialisation* the rule embeddings are zero, so every step is uniform over ``V(s)``:
``p0(derivation) = prod_t 1 / |V(s_t)|``. Choosing a pair uniformly is choosing token i with
probability ``n_i / |V(s)|`` and then one of its ``n_i`` fitting rules uniformly -- the rule is
uniform given the token whatever the order. Because a nonterminal's fitting rules depend only
on its symbol and depth (not on the order), the order is a mere schedule and the induced
distribution over designs is

    p0(design) = prod over the nonterminal occurrences x of the design's tree of 1 / n(x),

``n(x)`` = number of rules that expand x's symbol and fit its depth budget: exactly
``Grammar.sample(mode="rules")``'s distribution. (Proof: pre-draw an independent uniform rule
for every possible element path; any schedule that looks only at already revealed choices
builds the same tree from them.) The tests check this by exact dynamic programming over all
expansion orders.

Entropy
-------
Per step we compute the exact entropy ``H_t`` of the softmax and the entropy of its position
marginal ``Hpos_t``. Summed over a sampled derivation, ``sum_t H_t`` is an unbiased estimate of
the *derivation* entropy ``H(derivation) = H(design) + H(order | design)``; with ``order="any"``
that counts order randomness, which does not change the design. The rule part
``sum_t (H_t - Hpos_t)`` estimates a lower bound: ``B <= H(design) <= H(derivation)`` (exact at
initialisation, where ``B = H(design) = E sum_x log n(x)``). The PPO entropy bonus, as in the
reference, uses the per-step ``H_t``, so it also rewards keeping the expansion order random.
With ``order="first"`` all three are equal.

Batched sampling
----------------
States live on the model's device as padded ``(N, L)`` tensors of symbol ids, depths and
parent indices, and rules apply to a whole batch in one gather (learn/grammar_tables.py).
Every step's state is recorded (:class:`DerivationBatch`) so
:meth:`DesignDistribution.log_prob` can re-evaluate the derivations in one batched pass.
:class:`Design` objects of the samples are built on the host by the co-optimiser's
:class:`~nlimb.learn.design_builder.DesignBuilder`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.nn.attention import SDPBackend, sdpa_kernel

from .grammar_tables import GrammarTables, splice

__all__ = ["DerivationBatch", "DesignDistConfig", "DesignDistribution"]


def _sample_rows(probs: torch.Tensor, generator=None) -> torch.Tensor:
    """One index per row with the rows' probabilities, by inverse CDF with one uniform per row
    (cheaper than torch.multinomial's one exponential per entry; never picks a zero entry)."""
    c = probs.cumsum(-1)
    total = c[:, -1:]
    u = torch.rand((probs.shape[0], 1), generator=generator, device=probs.device, dtype=probs.dtype)
    v = torch.minimum(u * total, total * (1 - 1e-6))
    return torch.searchsorted(c, v, right=True)[:, 0].clamp_(max=probs.shape[1] - 1)


# ---- recorded derivations ----------------------------------------------------------------
@dataclass
class DerivationBatch:
    """N sampled derivations, padded to T steps and L tokens. Step t of design n is valid while
    ``t < num_steps[n]``; padded steps hold position 0, rule 0 and zero log-prob/entropy.

    ``tokens/depth/parent[n, t]`` and ``lengths[n, t]`` are the state *before* step t;
    ``final_tokens``/``final_lengths`` the complete designs' token sequences.
    """

    positions: torch.Tensor  # (N, T) long
    rules: torch.Tensor  # (N, T) long
    num_steps: torch.Tensor  # (N,) long
    tokens: torch.Tensor  # (N, T, L) long
    depth: torch.Tensor  # (N, T, L) long
    parent: torch.Tensor  # (N, T, L) long
    lengths: torch.Tensor  # (N, T) long
    log_probs: torch.Tensor  # (N, T) float: log-prob of each step's choice under the sampler
    entropies: torch.Tensor  # (N, T) float: exact entropy of each step's softmax
    position_entropies: torch.Tensor  # (N, T) float: entropy of its position marginal
    final_tokens: torch.Tensor  # (N, L) long
    final_lengths: torch.Tensor  # (N,) long

    def __len__(self) -> int:
        return self.positions.shape[0]

    @property
    def step_mask(self) -> torch.Tensor:
        T = self.positions.shape[1]
        return torch.arange(T, device=self.positions.device)[None, :] < self.num_steps[:, None]

    @property
    def log_prob(self) -> torch.Tensor:
        """(N,) exact log-probability of each derivation (the sampled expansion order included)."""
        return self.log_probs.sum(1)

    @property
    def entropy(self) -> torch.Tensor:
        """(N,) per-step entropies summed: a sample of the derivation entropy."""
        return self.entropies.sum(1)

    @property
    def rule_entropy(self) -> torch.Tensor:
        """(N,) sum of (step entropy - position entropy): a sample of a lower bound on H(design)."""
        return (self.entropies - self.position_entropies).sum(1)

    def choices(self, n: int | None = None):
        """Design n's ((position, rule), ...) as Python ints; all designs when n is None."""
        pos, rule, steps = self.positions.tolist(), self.rules.tolist(), self.num_steps.tolist()
        out = [tuple(zip(pos[k][: steps[k]], rule[k][: steps[k]])) for k in range(len(pos))]
        return out if n is None else out[n]

    def select(self, index) -> "DerivationBatch":
        return DerivationBatch(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    def to(self, device) -> "DerivationBatch":
        return DerivationBatch(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    _SAMPLED = ("log_probs", "entropies", "position_entropies")

    def checkpoint_state(self) -> dict:
        """The choices and the sampler's log-probs and entropies, on the CPU: the token states
        are a function of the choices (:meth:`DesignDistribution.restore` replays them), and
        they are 90% of the bytes of a checkpoint, which a run writes every iteration."""
        state = {name: getattr(self, name).to("cpu", torch.int16) for name in ("positions", "rules", "num_steps")}
        return state | {name: getattr(self, name).to("cpu", copy=True) for name in self._SAMPLED}

    @staticmethod
    def cat(batches: Sequence["DerivationBatch"], pad: int) -> "DerivationBatch":
        """Concatenate (e.g. gathered from several ranks), padding steps and tokens. ``pad`` is
        the model's pad symbol id (``DesignDistribution.pad``)."""
        T = max(b.positions.shape[1] for b in batches)
        L = max(b.tokens.shape[2] for b in batches)
        fill = {"tokens": pad, "final_tokens": pad, "parent": -1}
        out = {}
        for f in fields(DerivationBatch):
            parts = []
            for b in batches:
                x = getattr(b, f.name)
                if f.name in ("tokens", "depth", "parent"):
                    x = F.pad(x, (0, L - x.shape[2], 0, T - x.shape[1]), value=fill.get(f.name, 0))
                elif f.name == "final_tokens":
                    x = F.pad(x, (0, L - x.shape[1]), value=pad)
                elif x.dim() == 2:
                    x = F.pad(x, (0, T - x.shape[1]))
                parts.append(x)
            out[f.name] = torch.cat(parts)
        return DerivationBatch(**out)


# ---- the model ---------------------------------------------------------------------------
@dataclass
class DesignDistConfig:
    """Design-distribution settings; defaults are the reference's where it gives them."""

    embed_dim: int = 64
    num_heads: int = 4
    ff_dim: int = 256  # not given by the reference; 4 x embed_dim
    num_layers: int = 1
    dropout: float = 0.0
    parent_encoding: bool = True  # add a learned embedding of the tree parent's position
    order: str = "any"  # "any": one softmax over all pairs (reference); "first": depth-first order

    def __post_init__(self):
        if self.order not in ("any", "first"):
            raise ValueError(f"order must be 'any' or 'first', got {self.order!r}")


class DesignDistribution(nn.Module):
    """p_phi over the designs of a grammar (see the module docstring for the exact model).

    >>> dist = DesignDistribution(load_grammar("hexapod"))
    >>> records = dist.sample(2048, generator=torch.Generator().manual_seed(0))
    >>> logp, ent = dist.log_prob(records)       # differentiable, for PPO
    """

    def __init__(self, grammar, config: DesignDistConfig | None = None):
        super().__init__()
        self.grammar = grammar
        self.config = cfg = config or DesignDistConfig()
        self.tables = GrammarTables(grammar)
        self.pad = self.tables.pad
        self.num_rules = self.tables.num_rules
        self.max_len = self.tables.max_len
        self.max_steps = self.tables.max_steps
        for name, t in self.tables.to("cpu").items():
            self.register_buffer(name, t, persistent=False)
        d = cfg.embed_dim
        self.symbol_embed = nn.Embedding(self.tables.num_symbols + 1, d)
        self.pos_embed = nn.Embedding(self.max_len, d)
        self.parent_embed = nn.Embedding(self.max_len + 1, d) if cfg.parent_encoding else None
        layer = nn.TransformerEncoderLayer(d, cfg.num_heads, cfg.ff_dim, cfg.dropout, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.num_layers, enable_nested_tensor=False)
        self.rule_embed = nn.Embedding(self.num_rules, d)
        nn.init.zeros_(self.rule_embed.weight)  # zero logits: the first distribution is uniform

    @property
    def device(self) -> torch.device:
        return self.rule_embed.weight.device

    def _tables(self) -> dict:
        return {n: getattr(self, n) for n in ("frag_len", "frag_tokens", "frag_parent", "depth_inc")}

    # ---- checkpoints: refuse a state dict made for another grammar -------------------------
    def get_extra_state(self):
        return {"grammar": self.grammar.name, "fingerprint": self.grammar.fingerprint, "config": asdict(self.config)}

    def set_extra_state(self, state):
        if state and state.get("fingerprint") not in (None, self.grammar.fingerprint):
            raise ValueError(
                f"design-distribution checkpoint is for grammar '{state.get('grammar')}' "
                f"({state.get('fingerprint')}), not '{self.grammar.name}' ({self.grammar.fingerprint})"
            )

    # ---- one forward pass over a batch of states -------------------------------------------
    def forward(self, tok, dep, par, lengths):
        """Log-probabilities of every (position, rule) pair of each state.

        Args: (B, L) symbol ids, depths, parent indices and (B,) lengths.
        Returns ``(logp, valid)``, both (B, L * R) with pair (i, r) at ``i * R + r``; invalid
        pairs have ``logp = -inf``. A complete state (no valid pair) gets ``logp[:, 0] = 0`` so
        its row stays finite; ``valid`` is all false there.
        """
        B, L = tok.shape
        pad_mask = torch.arange(L, device=tok.device)[None, :] >= lengths[:, None]
        x = self.symbol_embed(tok) + self.pos_embed.weight[:L][None]
        if self.parent_embed is not None:
            x = x + self.parent_embed(par + 1)
        with sdpa_kernel(SDPBackend.MATH):  # a few dozen tokens: see ActorCritic.forward
            h = self.encoder(x, src_key_padding_mask=pad_mask)
        logits = h @ self.rule_embed.weight.t()  # (B, L, R)
        valid = self.valid[tok, dep.clamp(0, self.valid.shape[1] - 1)] & ~pad_mask[..., None]
        if self.config.order == "first":
            nonterminal = valid.any(-1)
            first = nonterminal.to(torch.uint8).argmax(-1)
            only = torch.arange(L, device=tok.device)[None, :] == first[:, None]
            valid = valid & only[..., None]
        valid = valid.reshape(B, L * self.num_rules)
        allowed = valid.clone()
        allowed[:, 0] |= ~valid.any(-1)
        logits = logits.reshape(B, L * self.num_rules).masked_fill(~allowed, -math.inf)
        return F.log_softmax(logits, -1), valid

    def _entropies(self, logp, L):
        """Exact per-state entropy and entropy of the position marginal."""
        safe = logp.masked_fill(torch.isinf(logp), 0.0)  # 0 * -inf would poison the gradient
        p = logp.exp()
        ent = -(p * safe).sum(-1)
        p_pos = p.reshape(p.shape[0], L, self.num_rules).sum(-1)
        ent_pos = -(p_pos * torch.log(p_pos.clamp_min(1e-30))).sum(-1)
        return ent, ent_pos

    def evaluate(self, tok, dep, par, lengths, pos, rule):
        """Log-prob of choosing (pos, rule) in each state and each state's entropy (with grad)."""
        L = int(lengths.max())
        logp, valid = self(tok[:, :L], dep[:, :L], par[:, :L], lengths)
        chosen = logp.gather(1, (pos * self.num_rules + rule)[:, None])[:, 0]
        ent, _ = self._entropies(logp, L)
        return chosen, ent

    # ---- sampling ---------------------------------------------------------------------------
    def _start(self, n):
        L = self.max_len
        tok = torch.full((n, L), self.pad, dtype=torch.long, device=self.device)
        dep = torch.zeros((n, L), dtype=torch.long, device=self.device)
        par = torch.full((n, L), -1, dtype=torch.long, device=self.device)
        m = self.start_tokens.shape[0]
        tok[:, :m], dep[:, :m], par[:, :m] = self.start_tokens, self.start_depth, self.start_parent
        return tok, dep, par, torch.full((n,), m, dtype=torch.long, device=self.device)

    @torch.no_grad()
    def sample(self, num: int, generator: torch.Generator | None = None, greedy: bool = False) -> DerivationBatch:
        """Sample ``num`` derivations to completion in one batch on the model's device.

        One forward pass per step for the whole batch (at most ``max_steps`` steps). ``generator``
        must live on the model's device; ``greedy`` takes the most likely pair at every step.
        """
        return self._roll(num, generator=generator, greedy=greedy)

    def _roll(self, num, generator=None, greedy=False, forced=None):
        tok, dep, par, length = self._start(num)
        R, dev = self.num_rules, self.device
        names = ("positions", "rules", "tokens", "depth", "parent", "lengths", "log_probs", "entropies", "position_entropies")
        rec = {k: [] for k in names}
        steps = torch.zeros(num, dtype=torch.long, device=dev)
        for t in range(self.max_steps + 1):
            # Only unfinished rows go through the model, cropped to their longest state.
            nonterminal = self.valid[tok, dep.clamp(0, self.valid.shape[1] - 1)].any(-1)
            alive = nonterminal.any(-1)
            idx = alive.nonzero()[:, 0]
            if idx.numel() == 0:
                break
            if t == self.max_steps:
                raise RuntimeError("derivation longer than the grammar's bound; GrammarTables is wrong")
            L = int(length[idx].max())
            logp, valid = self(tok[idx, :L], dep[idx, :L], par[idx, :L], length[idx])
            if forced is not None:
                choice = forced[idx, t]
                ok = (choice < valid.shape[1]) & valid.gather(1, choice.clamp(0, valid.shape[1] - 1)[:, None])[:, 0]
                if not bool(ok.all()):
                    bad = int(idx[(~ok).nonzero()[0, 0]])
                    raise ValueError(f"derivation {bad}: step {t} chooses a pair that is not valid in its state")
            elif greedy:
                choice = logp.argmax(-1)
            else:
                choice = _sample_rows(logp.exp(), generator)
            ent, ent_pos = self._entropies(logp, L)
            pos, rule = choice // R, choice % R
            full = lambda x, dtype: torch.zeros(num, dtype=dtype, device=dev).index_copy_(0, idx, x)  # noqa: E731
            rec["positions"].append(full(pos, torch.long))
            rec["rules"].append(full(rule, torch.long))
            rec["tokens"].append(tok)
            rec["depth"].append(dep)
            rec["parent"].append(par)
            rec["lengths"].append(length)
            rec["log_probs"].append(full(logp.gather(1, choice[:, None])[:, 0], logp.dtype))
            rec["entropies"].append(full(ent, logp.dtype))
            rec["position_entropies"].append(full(ent_pos, logp.dtype))
            steps = steps + alive.long()
            new = splice(self._tables(), tok[idx], dep[idx], par[idx], length[idx], pos, rule, self.pad)
            tok, dep, par, length = (x.index_copy(0, idx, y) for x, y in zip((tok, dep, par, length), new))
        out = {}
        for k, v in rec.items():
            if v:
                out[k] = torch.stack(v, 1)
            elif k in ("tokens", "depth", "parent"):
                out[k] = torch.zeros((num, 0, self.max_len), dtype=torch.long, device=dev)
            else:
                out[k] = torch.zeros((num, 0), dtype=torch.long if k in names[:2] + ("lengths",) else torch.float32, device=dev)
        return DerivationBatch(num_steps=steps, final_tokens=tok, final_lengths=length, **out)

    @torch.no_grad()
    def replay(self, positions: torch.Tensor, rules: torch.Tensor, num_steps: torch.Tensor | None = None) -> DerivationBatch:
        """Rebuild full records from choices alone (e.g. after gathering (N, T) choices from other
        ranks), with log-probs and entropies under the current parameters."""
        positions, rules = positions.to(self.device), rules.to(self.device)
        forced = positions * self.num_rules + rules
        if forced.shape[1] < self.max_steps:
            forced = F.pad(forced, (0, self.max_steps - forced.shape[1]))
        rec = self._roll(positions.shape[0], forced=forced)
        if num_steps is not None and not torch.equal(rec.num_steps.cpu(), num_steps.cpu()):
            raise ValueError("replayed derivations have a different number of steps than recorded")
        return rec

    def restore(self, state: dict) -> DerivationBatch:
        """Records from :meth:`DerivationBatch.checkpoint_state`: replayed, with the log-probs and
        entropies of the original sampling (not the current parameters')."""
        rec = self.replay(state["positions"].long(), state["rules"].long(), state["num_steps"].long())
        return replace(rec, **{name: state[name].to(self.device) for name in DerivationBatch._SAMPLED})

    # ---- re-evaluation -------------------------------------------------------------------------
    def step_log_probs(self, records: DerivationBatch, chunk: int = 8192):
        """(N, T) log-prob of each recorded step and (N, T) step entropy under the current
        parameters (zero at padded steps), with gradient.

        All valid steps are evaluated in batches of ``chunk`` states, sorted by length so each
        batch is cropped to its own longest state.
        """
        records = records.to(self.device)
        mask = records.step_mask
        n_idx, t_idx = mask.nonzero(as_tuple=True)
        order = torch.argsort(records.lengths[n_idx, t_idx], stable=True)
        n_idx, t_idx = n_idx[order], t_idx[order]
        outs_l, outs_e = [], []
        for s in range(0, n_idx.numel(), chunk):
            n, t = n_idx[s : s + chunk], t_idx[s : s + chunk]
            lp, e = self.evaluate(
                records.tokens[n, t], records.depth[n, t], records.parent[n, t], records.lengths[n, t],
                records.positions[n, t], records.rules[n, t],
            )
            outs_l.append(lp)
            outs_e.append(e)
        logp = torch.zeros(mask.shape, device=self.device)
        ent = torch.zeros(mask.shape, device=self.device)
        if outs_l:
            logp = logp.index_put((n_idx, t_idx), torch.cat(outs_l))
            ent = ent.index_put((n_idx, t_idx), torch.cat(outs_e))
        return logp, ent

    def log_prob(self, records: DerivationBatch, chunk: int = 8192):
        """(N,) derivation log-probs and (N,) summed step entropies under the current parameters."""
        logp, ent = self.step_log_probs(records, chunk)
        return logp.sum(1), ent.sum(1)

    @torch.no_grad()
    def entropy(self, num_samples: int = 2048, generator: torch.Generator | None = None) -> dict:
        """Entropy estimates for logging, from ``num_samples`` fresh samples (nats).

        ``derivation``: mean summed step entropy (unbiased for H(derivation) >= H(design));
        ``rule``: mean summed rule-given-position entropy (a lower bound on H(design));
        ``neg_log_prob``: mean -log p(derivation), another unbiased estimate of H(derivation).
        """
        rec = self.sample(num_samples, generator)
        return {
            "derivation": float(rec.entropy.mean()),
            "rule": float(rec.rule_entropy.mean()),
            "neg_log_prob": float(-rec.log_prob.mean()),
            "steps": float(rec.num_steps.float().mean()),
        }
