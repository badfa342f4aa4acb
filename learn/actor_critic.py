"""Design-conditioned actor-critic: one transformer that drives every body (paper IV-B).

Data flow for E envs with B body slots, G geom slots, D dof slots (C = ``embed_dim``):

    geom  (E,G,9)  -> geom MLP  -> scatter-add to its body -> LayerNorm -> (E,B,C)
    dof   (E,D,12) -> joint MLP -> scatter-add to its body -> LayerNorm -> (E,B,C)
    body  (E,B,17) -> body MLP  ----------------------------> LayerNorm -> (E,B,C)
    global (E,14)  -> global MLP -> broadcast to bodies ----> LayerNorm -> (E,B,C)
    concat -> (E,B,4C) + index embedding + parent embedding
    -> TransformerEncoder (key padding from body_mask) -> (E,B,4C)
    terrain MLP (E,140)->(E,T), joined to every token: h (E,B,4C+T)
    value  = masked mean over bodies of value_head(h)                          -> (E,)
    mean_d = action_head(h[body of d] || LayerNorm(joint MLP(dof_d)))        -> (E,D)
    (h and the joins are never built: the heads' first layers apply their weights in blocks)
    (the heads' output layers are float32 reductions, also under autocast)
    (with run.bf16_norms the norms return bf16 under autocast: the tokens and the encoder's
    residual stream are bf16, not float32; :class:`LayerNorm`)

With a :class:`TokenPacking` (PPO's update passes one) the encoder's projections, feed-forward
and norms and the heads run on the real bodies and dofs only (the embedding MLPs stay padded),
gathered into (capacity, ...) rows; only the attention itself sees the padded (E,B) layout.

Padding never changes an output: padded inputs are replaced by zeros before any layer (so
NaN/inf garbage cannot leak, not even into gradients), padded geom/dof embeddings are zeroed
before the scatter-add, padded bodies are masked as attention keys, and every reduction is
masked. Compile-friendly: no data-dependent Python control flow, no ``.item()``.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.nn.attention import SDPBackend, sdpa_kernel

from .spaces import Obs, ObsSpec

LOG_2PI = math.log(2.0 * math.pi)


def _zero_padded(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """x (..., F), mask (...) bool -> x with padded rows set to 0.

    ``where`` rather than a multiply: 0 * NaN is NaN, and garbage in padded slots is allowed.
    """
    return torch.where(mask.unsqueeze(-1), x, torch.zeros((), dtype=x.dtype, device=x.device))


def _linear_blocks(layer: nn.Linear, d: int, tokens: torch.Tensor, per_env: torch.Tensor,
                   env_of_token: torch.Tensor | None = None) -> torch.Tensor:
    """``layer`` on [tokens || per_env (E,T) of each token's env], without the concatenation:
    the per-env block and the bias once per env. tokens (E,B,d), or packed rows (N,d) with
    ``env_of_token`` (N,). Columns past d + T are left to the caller."""
    T = per_env.shape[-1]
    env_part = F.linear(per_env, layer.weight[:, d : d + T], layer.bias)
    env_part = env_part.unsqueeze(1) if env_of_token is None else env_part[env_of_token]
    return F.linear(tokens, layer.weight[:, :d]) + env_part


class _ScalarLinearFP32(torch.autograd.Function):
    """A one-output linear layer on x (..., H) in float32, whatever x's dtype -> (...).

    Forward: a product and a sum, which compiles to one reduction that reads x in its own
    dtype (F.linear would need a float32 copy of x: 1 GB a minibatch for the action head's
    (32768, 30, 256) bf16 input, and again in the backward). Backward: the weight gradient is
    a matmul in x's dtype with float32 accumulation; as a reduction over a million rows it
    compiled to one slow kernel (docs/PERFORMANCE.md).
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        acc = torch.promote_types(x.dtype, torch.float32)
        return (x.to(acc) * weight[0].to(acc)).sum(-1) + bias[0].to(acc)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        grad_x = (grad.unsqueeze(-1) * weight[0].to(grad.dtype)).to(x.dtype)
        rows = grad.reshape(1, -1).to(x.dtype)
        grad_weight = (rows @ x.reshape(-1, x.shape[-1])).to(weight.dtype)
        grad_bias = grad.sum().reshape(1).to(weight.dtype)
        return grad_x, grad_weight, grad_bias


class _AddBias(torch.autograd.Function):
    """y + bias in y's dtype, whose bias gradient is a matmul with a row of ones.

    As the column sum it usually is, over a minibatch's half a million tokens, Inductor fused
    the attention's in-projection bias gradient with the q/k/v split's backward into one slow
    reduction, the update's largest kernel (docs/PERFORMANCE.md).
    """

    @staticmethod
    def forward(ctx, y: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        ctx.bias_dtype = bias.dtype
        return y + bias.to(y.dtype)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        rows = grad.reshape(-1, grad.shape[-1])
        ones = torch.ones(1, rows.shape[0], dtype=rows.dtype, device=rows.device)
        return grad, (ones @ rows).reshape(-1).to(ctx.bias_dtype)


# The memory-efficient attention kernel works in 64-token tiles; a design has at most a
# dozen or so body tokens, so one env's sequence leaves most of each tile empty.
ATTENTION_TILE = 64


def envs_per_sequence(num_envs: int, tokens: int, device: torch.device) -> int:
    """How many envs' token sequences :func:`packed_attention` joins into one: as many as
    fill one kernel tile, and a divisor of ``num_envs``. One on the CPU, whose plain-maths
    attention would only do more work on the longer sequences."""
    if device.type != "cuda":
        return 1
    pack = max(ATTENTION_TILE // tokens, 1)
    while num_envs % pack:
        pack -= 1
    return pack


def packed_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_padding: torch.Tensor,
                     pack: int) -> torch.Tensor:
    """Scaled dot-product attention of each env's tokens over its own unpadded tokens.

    q, k, v (E, L, h, d/h) (any strides), key_padding (E, L) bool, True where a key is
    padding; every env keeps at least one key -> (E, L, h, d/h).

    ``pack`` envs share one sequence of pack * L tokens, in which a block-diagonal mask keeps
    every query to its own env's keys (the other envs' weights are exactly zero), so each
    kernel tile holds several envs instead of one mostly empty env. The result is the same
    maths for any ``pack`` that divides E.
    """
    E, L, heads, dh = q.shape
    n, S = E // pack, pack * L
    # (E, L) -> (E/pack, pack*L) is a view: the envs' sequences lie end to end.
    q, k, v = (t.reshape(n, S, heads, dh).transpose(1, 2) for t in (q, k, v))  # (n,h,S,dh)
    if pack == 1:
        mask = torch.where(key_padding, float("-inf"), 0.0).to(q.dtype).view(n, 1, 1, S)
    else:
        env_of_token = torch.arange(S, device=q.device) // L
        same_env = env_of_token.unsqueeze(1) == env_of_token.unsqueeze(0)  # (S,S)
        allowed = same_env & ~key_padding.reshape(n, 1, 1, S)  # (n,1,S,S)
        # The mask's rows padded to a multiple of 8 elements: the kernel wants aligned strides
        # and would otherwise copy the mask into such a buffer itself.
        width = -(-S // 8) * 8
        mask = torch.full((n, 1, S, width), float("-inf"), dtype=q.dtype, device=q.device)
        mask[..., :S].masked_fill_(allowed, 0.0)
        mask = mask[..., :S]
    # cuDNN's fused kernel is slow for a few dozen tokens and flash attention takes no mask;
    # memory-efficient or plain maths are left.
    with sdpa_kernel([SDPBackend.EFFICIENT_ATTENTION, SDPBackend.MATH]):
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    return out.transpose(1, 2).reshape(E, L, heads, dh)


class TokenPacking(NamedTuple):
    """Where a minibatch's real body tokens and dofs go when packed (:func:`plan_packing`).

    ``body_rows`` (Cb,): flat body slots ``e * B + b``, the real ones first in order, then
    padded ones as filler up to the capacity; ``body_slot`` (E*B,): each real slot's row in
    the packed tensor (meaningless at padding). ``dof_rows`` (Cd,) and ``dof_slot`` (E*D,)
    likewise for dof slots ``e * D + j``.
    """

    body_rows: torch.Tensor
    body_slot: torch.Tensor
    dof_rows: torch.Tensor
    dof_slot: torch.Tensor


def _pack_index(mask: torch.Tensor, capacity: int) -> tuple[torch.Tensor, torch.Tensor]:
    """mask (N,) bool, at most ``capacity`` True -> (rows (capacity,), slot (N,)) as in
    :class:`TokenPacking`. A stable sort keeps the real rows in order; the filler rows are
    padded slots, whose tokens are finite (padded inputs are zeroed first), and their outputs
    are never unpacked."""
    rows = torch.argsort((~mask).to(torch.uint8), stable=True)[:capacity]
    slot = (torch.cumsum(mask, 0) - 1).clamp(0, capacity - 1)
    return rows, slot


def plan_packing(body_mask: torch.Tensor, dof_mask: torch.Tensor, body_capacity: int,
                 dof_capacity: int) -> TokenPacking:
    """The packing of body_mask (E,B) and dof_mask (E,D) into rows of the given capacities,
    each at least its mask's number of real entries (a smaller one drops tokens silently:
    the caller counts, as PPO.update does once per update)."""
    body_rows, body_slot = _pack_index(body_mask.reshape(-1), body_capacity)
    dof_rows, dof_slot = _pack_index(dof_mask.reshape(-1), dof_capacity)
    return TokenPacking(body_rows, body_slot, dof_rows, dof_slot)


def _unpack(packed: torch.Tensor, slot: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """packed (C, ...) rows -> (N, ...) in the padded layout, zero at padding (mask (N,))."""
    mask = mask.reshape(mask.shape[0], *([1] * (packed.dim() - 1)))
    return torch.where(mask, packed[slot], torch.zeros((), dtype=packed.dtype, device=packed.device))


class LayerNorm(nn.LayerNorm):
    """``nn.LayerNorm`` that, with ``keep_autocast_dtype`` set and autocast on, returns the
    autocast dtype instead of float32.

    Autocast runs layer norms in float32 and returns float32, so every tensor between two norms
    (the tokens, the encoder's residual stream) becomes float32 too, and the memory-bound
    elementwise kernels around them move twice the bytes. The statistics and the affine map
    stay float32 here (compiled, the up- and down-casts fuse into the norm's one kernel); only
    the output is rounded. Without autocast it is ``nn.LayerNorm``.
    """

    keep_autocast_dtype = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        device = x.device.type
        if not (self.keep_autocast_dtype and torch.is_autocast_enabled(device)):
            return super().forward(x)
        dtype = torch.get_autocast_dtype(device)
        with torch.autocast(device, enabled=False):
            out = F.layer_norm(x.float(), self.normalized_shape, self.weight, self.bias, self.eps)
        return out.to(dtype)


class EncoderLayer(nn.TransformerEncoderLayer):
    """``nn.TransformerEncoderLayer`` (pre-norm, batch first) whose self-attention block is
    written out with the layer's own parameters, so state dicts are those of the stock layer.

    Three things differ from ``nn.MultiheadAttention``'s path, all for speed on a GPU: the
    attention runs in PyTorch's memory-efficient kernel where the device has it (plain maths
    elsewhere; faster than plain maths, docs/PERFORMANCE.md), several envs may share one of its
    sequences (:func:`packed_attention`), and the in-projection's bias gradient is a matmul
    (:class:`_AddBias`). A key padding mask is required; other masks are not supported.
    ``envs_per_sequence``: envs to one attention sequence; None chooses by
    :func:`envs_per_sequence` (run.pack_attention sets it).
    """

    envs_per_sequence: int | None = 1

    def __init__(self, d_model: int, *args, **kwargs) -> None:
        super().__init__(d_model, *args, **kwargs)
        # Same parameters and initial values, so state dicts are unchanged.
        stock = self.norm1
        like = dict(eps=stock.eps, bias=stock.bias is not None, device=stock.weight.device, dtype=stock.weight.dtype)
        self.norm1 = LayerNorm(d_model, **like)
        self.norm2 = LayerNorm(d_model, **like)

    def _attend(self, qkv: torch.Tensor, padding: torch.Tensor) -> torch.Tensor:
        """qkv (E,L,3d) projected, padding (E,L) bool -> attention output (E,L,d), before
        the out-projection."""
        E, L, d3 = qkv.shape
        heads = self.self_attn.num_heads
        q, k, v = qkv.view(E, L, 3, heads, d3 // (3 * heads)).unbind(2)  # (E,L,h,d/h)
        pack = self.envs_per_sequence or envs_per_sequence(E, L, qkv.device)
        return packed_attention(q, k, v, padding, pack).reshape(E, L, d3 // 3)

    def _in_projection(self, x: torch.Tensor) -> torch.Tensor:
        mha = self.self_attn
        return _AddBias.apply(F.linear(x, mha.in_proj_weight), mha.in_proj_bias)

    def _sa_block(self, x, attn_mask, key_padding_mask, is_causal=False):
        if attn_mask is not None or is_causal or key_padding_mask is None:
            raise ValueError("EncoderLayer takes a key padding mask only")
        # TransformerEncoder made the mask additive (0 or -inf, one row per env).
        out = self._attend(self._in_projection(x), key_padding_mask != 0)
        return self.dropout1(self.self_attn.out_proj(out))

    def forward_packed(self, x: torch.Tensor, padding: torch.Tensor, body_mask: torch.Tensor,
                       packing: TokenPacking) -> torch.Tensor:
        """The layer (pre-norm, as ``forward``) on packed body tokens x (Cb,d); padding (E,B)
        bool keys to mask, body_mask (E,B). Only the attention sees the padded layout."""
        E, B = padding.shape
        qkv = _unpack(self._in_projection(self.norm1(x)), packing.body_slot, body_mask.reshape(-1))
        out = self._attend(qkv.view(E, B, -1), padding).reshape(E * B, -1)[packing.body_rows]
        x = x + self.dropout1(self.self_attn.out_proj(out))
        return x + self._ff_block(self.norm2(x))


def _linear_to_scalar_fp32(layer: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """``layer`` (one output) on x (..., H) in float32, also under autocast -> (...)."""
    return _ScalarLinearFP32.apply(x, layer.weight, layer.bias)


def mlp(sizes: list[int], activation: type[nn.Module] = nn.ELU) -> nn.Sequential:
    """Linear layers with ``activation`` between them (none after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


# ---------------------------------------------------------------------------------------------
# Masked diagonal Gaussian over dof slots. Written out (rather than torch.distributions) so it
# is cheap, compile-friendly and in float32 even when the network ran in bf16.
# ---------------------------------------------------------------------------------------------


def masked_gaussian_log_prob(
    actions: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """Sum over real dofs of log N(actions | mean, std). (E,D) x3, mask (E,D) bool -> (E,)."""
    # Zero padded actions first: the engine ignores them, so they may be garbage, and NaN
    # there would reach std's gradient through the where() below (0 * NaN).
    actions = torch.where(mask, actions, 0.0)
    z = (actions - mean) / std
    logp = -0.5 * z.square() - torch.log(std) - 0.5 * LOG_2PI
    return torch.where(mask, logp, 0.0).sum(-1)


def masked_gaussian_entropy(std: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Sum over real dofs of the Gaussian entropy. std (E,D) (or broadcastable), mask (E,D) -> (E,)."""
    ent = (0.5 + 0.5 * LOG_2PI + torch.log(std)).expand(mask.shape)
    return torch.where(mask, ent, 0.0).sum(-1)


def masked_gaussian_kl(
    mean0: torch.Tensor,
    std0: torch.Tensor,
    mean1: torch.Tensor,
    std1: torch.Tensor,
    mask: torch.Tensor,
) -> torch.Tensor:
    """KL(N0 || N1) summed over real dofs. All (E,D), mask (E,D) bool -> (E,)."""
    kl = (
        torch.log(std1 / std0)
        + (std0.square() + (mean0 - mean1).square()) / (2.0 * std1.square())
        - 0.5
    )
    return torch.where(mask, kl, 0.0).sum(-1)


class ActorCritic(nn.Module):
    """Transformer actor-critic over per-body tokens of a padded design batch.

    Args:
        spec: feature widths and table sizes (see :class:`nlimb.learn.spaces.ObsSpec`).
        embed_dim: width C of each of the four per-body embeddings; tokens are 4C wide
            (reference: 64 -> d_model 256).
        mlp_hidden: hidden width of the two-layer embedding MLPs (reference: 2C).
        num_heads, ff_dim, num_layers: transformer encoder (reference: 4, 512, 1).
        terrain_hidden: width of the three terrain-MLP layers (reference: 256).
        head_hidden: hidden width of the action and value heads (reference: 256).
        init_std: initial action std.
        log_std_mode: ``"scalar"`` -- one state-independent log-std shared by every dof of
            every design (reference); ``"per_dof"`` -- one per dof *slot* (``spec.max_dofs``
            of them). Slots mean different joints in different designs, so per-slot only makes
            sense if the engine orders dofs consistently; scalar is the default.
        log_std_bounds: clamp for the log-std, keeps the ratio finite if it drifts.
    """

    def __init__(
        self,
        spec: ObsSpec = ObsSpec(),
        embed_dim: int = 64,
        mlp_hidden: int = 128,
        num_heads: int = 4,
        ff_dim: int = 512,
        num_layers: int = 1,
        terrain_hidden: int = 256,
        head_hidden: int = 256,
        init_std: float = 1.0,
        log_std_mode: Literal["scalar", "per_dof"] = "scalar",
        log_std_bounds: tuple[float, float] = (-5.0, 2.0),
    ) -> None:
        super().__init__()
        if log_std_mode not in ("scalar", "per_dof"):
            raise ValueError(f"log_std_mode must be 'scalar' or 'per_dof', got {log_std_mode!r}")
        self.spec = spec
        self.embed_dim = C = embed_dim
        self.d_model = d = 4 * embed_dim
        self.log_std_mode = log_std_mode
        self.log_std_bounds = log_std_bounds

        # Per-entity embeddings. LayerNorm after the sums: a body's geom/dof count varies, so the
        # raw sums vary in scale across designs.
        self.geom_mlp = mlp([spec.geom_dim, mlp_hidden, C])
        self.joint_mlp = mlp([spec.dof_dim, mlp_hidden, C])
        self.body_mlp = mlp([spec.body_dim, mlp_hidden, C])
        self.global_mlp = mlp([spec.global_dim, mlp_hidden, C])
        self.geom_norm = LayerNorm(C)
        self.joint_norm = LayerNorm(C)
        self.body_norm = LayerNorm(C)
        self.global_norm = LayerNorm(C)
        self.dof_norm = LayerNorm(C)  # per-dof embedding fed to the action head

        # Learned tree positional encoding: own slot + parent slot (slot 0 = "no parent").
        self.index_embedding = nn.Embedding(spec.max_bodies, d)
        self.parent_embedding = nn.Embedding(spec.max_bodies + 1, d)
        # Each std 1/sqrt(2): their sum has unit variance, like the layer-normed features.
        nn.init.normal_(self.index_embedding.weight, std=0.5**0.5)
        nn.init.normal_(self.parent_embedding.weight, std=0.5**0.5)

        # ELU (as in the reference) also keeps the encoder off nn.TransformerEncoderLayer's
        # inference fast path, which only exists for relu/gelu, so train and eval run the same maths.
        layer = EncoderLayer(
            d_model=d,
            nhead=num_heads,
            dim_feedforward=ff_dim,
            dropout=0.0,
            activation=F.elu,
            batch_first=True,
            norm_first=True,
        )
        # No nested tensors: they drop padded rows (shape changes, fast path, compile breaks).
        self.encoder = nn.TransformerEncoder(layer, num_layers=num_layers, enable_nested_tensor=False)

        self.terrain_mlp = mlp([spec.terrain_dim, terrain_hidden, terrain_hidden, terrain_hidden])
        h = d + terrain_hidden
        # Heads: hidden layer, then an output layer run in float32 even under autocast -- in
        # bf16 a value near -10 has a resolution of 0.06, enough noise to destabilise the value
        # regression (seen on a synthetic task), and the action mean feeds the log-ratio.
        self.value_head = nn.Sequential(nn.Linear(h, head_hidden), nn.ELU())
        self.value_out = nn.Linear(head_hidden, 1)
        self.action_head = nn.Sequential(nn.Linear(h + C, head_hidden), nn.ELU())
        self.action_out = nn.Linear(head_hidden, 1)
        # Start with near-zero means so the first policy is the log-std noise around 0.
        nn.init.orthogonal_(self.action_out.weight, gain=0.01)
        nn.init.zeros_(self.action_out.bias)

        n_std = 1 if log_std_mode == "scalar" else spec.max_dofs
        self.log_std = nn.Parameter(torch.full((n_std,), math.log(init_std)))

    @property
    def norms_keep_autocast_dtype(self) -> bool:
        """Whether the layer norms return the autocast dtype (all of them, or none)."""
        return self.geom_norm.keep_autocast_dtype

    def keep_norms_in_autocast_dtype(self, on: bool) -> None:
        """Under autocast, the layer norms return the autocast dtype (:class:`LayerNorm`), so
        the tokens and the encoder's residual stream are bf16 rather than float32
        (run.bf16_norms). No effect without autocast."""
        for module in self.modules():
            if isinstance(module, LayerNorm):
                module.keep_autocast_dtype = on

    # -----------------------------------------------------------------------------------------
    def forward(self, obs: Obs, packing: TokenPacking | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (contract in :mod:`nlimb.learn.spaces`) -> action mean (E,D) float32, 0 at padded
        dofs, and value (E,) float32. ``packing`` (:func:`plan_packing` of obs's masks) runs
        the per-token layers on the real tokens only: the same outputs."""
        body_mask = obs["body_mask"]
        geom_mask = obs["geom_mask"]
        dof_mask = obs["dof_mask"]
        E, B = body_mask.shape
        if B > self.spec.max_bodies:  # static shape check, not data-dependent
            raise ValueError(f"{B} body slots exceed max_bodies={self.spec.max_bodies}")

        # Padded geoms/dofs point at body 0 and carry an all-zero embedding there.
        geom_body = torch.where(geom_mask, obs["geom_body"].long(), 0)
        dof_body = torch.where(dof_mask, obs["dof_body"].long(), 0)

        geom_e = _zero_padded(self.geom_mlp(_zero_padded(obs["geom"], geom_mask)), geom_mask)
        dof_e = self.joint_mlp(_zero_padded(obs["dof"], dof_mask))  # (E,D,C), reused by the head
        joint_e = _zero_padded(dof_e, dof_mask)
        C = geom_e.shape[-1]
        geom_sum = geom_e.new_zeros(E, B, C).scatter_add(
            1, geom_body.unsqueeze(-1).expand(-1, -1, C), geom_e
        )
        joint_sum = joint_e.new_zeros(E, B, C).scatter_add(
            1, dof_body.unsqueeze(-1).expand(-1, -1, C), joint_e
        )
        body_e = self.body_mlp(_zero_padded(obs["body"], body_mask))
        global_e = self.global_norm(self.global_mlp(obs["global"]))
        tokens = torch.cat(
            [
                self.geom_norm(geom_sum),
                self.joint_norm(joint_sum),
                self.body_norm(body_e),
                global_e.unsqueeze(1).expand(-1, B, -1),
            ],
            dim=-1,
        )

        slot = torch.arange(B, device=body_mask.device)
        parent = torch.where(body_mask, obs["body_parent"].long(), -1) + 1  # -1 -> "no parent" 0
        # Positional tables as a slice and a one-hot product, not lookups: every env indexes the
        # same 13 rows, and a lookup's backward is a scatter-add that serialises on them;
        # these backwards are a reduction and a matmul. Under autocast the product runs in
        # bf16, like every other layer (exact for the one-hot).
        parent_table = self.parent_embedding.weight
        parent_e = F.one_hot(parent, parent_table.shape[0]).to(parent_table.dtype) @ parent_table
        index_e = self.index_embedding.weight[:B].unsqueeze(0)
        if self.norms_keep_autocast_dtype:
            # Else the float32 table would promote the bf16 norms' tokens back to float32.
            index_e, parent_e = index_e.to(tokens.dtype), parent_e.to(tokens.dtype)
        tokens = tokens + index_e + parent_e

        # Keep slot 0 as a key even in an all-padding env: a query with every key masked gives
        # NaN from the softmax. Real envs always have their root there, so this changes nothing.
        key_padding = ~body_mask & (slot != 0).unsqueeze(0)
        terrain_e = self.terrain_mlp(obs["terrain"])
        if packing is None:
            x = self.encoder(tokens, src_key_padding_mask=key_padding)
            mean, v_tok = self._heads(x, terrain_e, dof_e, dof_body)
        else:
            mean, v_tok = self._forward_packed(tokens, key_padding, terrain_e, dof_e, dof_body, obs, packing)
        mean = torch.where(dof_mask, mean, 0.0)

        # Value: masked mean over real bodies.
        n_bodies = body_mask.sum(-1).clamp(min=1)
        value = torch.where(body_mask, v_tok, 0.0).sum(-1) / n_bodies
        return mean, value

    # The heads' first layers act on [token, terrain] and, for actions, the dof's own embedding.
    # Their weights are applied in column blocks (the same maths): the terrain block once per env,
    # the token block once per body, and only the 256-wide result is gathered to the dofs.
    # Concatenating first built (E,D,d+T+C) float32 tensors (docs/PERFORMANCE.md).
    def _heads(self, x, terrain_e, dof_e, dof_body) -> tuple[torch.Tensor, torch.Tensor]:
        """Encoded tokens x (E,B,d) -> action means (E,D) and per-token values (E,B), float32."""
        d = x.shape[-1]
        v_hidden = self.value_head[1](_linear_blocks(self.value_head[0], d, x, terrain_e))
        a_body = _linear_blocks(self.action_head[0], d, x, terrain_e)
        a_pre = torch.gather(a_body, 1, dof_body.unsqueeze(-1).expand(-1, -1, a_body.shape[-1]))
        a_pre = a_pre + F.linear(self.dof_norm(dof_e), self.action_head[0].weight[:, d + terrain_e.shape[-1]:])
        mean = _linear_to_scalar_fp32(self.action_out, self.action_head[1](a_pre))
        return mean, _linear_to_scalar_fp32(self.value_out, v_hidden)

    def _forward_packed(self, tokens, key_padding, terrain_e, dof_e, dof_body, obs: Obs,
                        packing: TokenPacking) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`_heads` after the encoder, on the real tokens and dofs of ``packing`` only."""
        E, B, d = tokens.shape
        D = dof_e.shape[1]
        body_mask, dof_mask = obs["body_mask"].reshape(-1), obs["dof_mask"].reshape(-1)
        x = tokens.reshape(E * B, d)[packing.body_rows]  # (Cb,d)
        for layer in self.encoder.layers:
            x = layer.forward_packed(x, key_padding, obs["body_mask"], packing)
        if self.encoder.norm is not None:
            x = self.encoder.norm(x)
        env_of_body = packing.body_rows // B
        v_hidden = self.value_head[1](_linear_blocks(self.value_head[0], d, x, terrain_e, env_of_body))
        a_body = _linear_blocks(self.action_head[0], d, x, terrain_e, env_of_body)  # (Cb,H)
        # Each packed dof's body, as a row of a_body.
        body_of_dof = (packing.dof_rows // D) * B + dof_body.reshape(-1)[packing.dof_rows]
        a_pre = a_body[packing.body_slot[body_of_dof]]
        dof_p = self.dof_norm(dof_e.reshape(E * D, -1)[packing.dof_rows])
        a_pre = a_pre + F.linear(dof_p, self.action_head[0].weight[:, d + terrain_e.shape[-1]:])
        mean = _linear_to_scalar_fp32(self.action_out, self.action_head[1](a_pre))
        v_tok = _linear_to_scalar_fp32(self.value_out, v_hidden)
        return (_unpack(mean, packing.dof_slot, dof_mask).view(E, D),
                _unpack(v_tok, packing.body_slot, body_mask).view(E, B))

    def action_std(self, mean: torch.Tensor) -> torch.Tensor:
        """State-independent std broadcast to ``mean``'s shape (E,D), float32."""
        log_std = self.log_std.float().clamp(*self.log_std_bounds)
        if self.log_std_mode == "per_dof":
            D = mean.shape[-1]
            if D > self.log_std.shape[0]:
                raise ValueError(f"{D} dof slots exceed max_dofs={self.log_std.shape[0]}")
            log_std = log_std[:D]
        return log_std.exp().expand(mean.shape)

    def value(self, obs: Obs) -> torch.Tensor:
        """obs -> value (E,)."""
        return self(obs)[1]

    def act(
        self, obs: Obs, deterministic: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample actions.

        Returns ``actions`` (E,D) (raw Gaussian sample, not clipped; 0 at padded dofs),
        ``log_prob`` (E,) over real dofs, ``value`` (E,), ``mean`` (E,D), ``std`` (E,D).
        With ``deterministic`` the actions are the means.
        """
        mean, value = self(obs)
        std = self.action_std(mean)
        if deterministic:
            actions = mean
        else:
            actions = torch.where(obs["dof_mask"], mean + std * torch.randn_like(mean), 0.0)
        log_prob = masked_gaussian_log_prob(actions, mean, std, obs["dof_mask"])
        return actions, log_prob, value, mean, std

    def evaluate_with_dist(
        self, obs: Obs, actions: torch.Tensor, packing: TokenPacking | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """obs, actions (E,D) -> log_prob (E,), entropy (E,), value (E,), mean (E,D), std (E,D).
        ``packing`` as in :meth:`forward`."""
        mean, value = self(obs, packing)
        std = self.action_std(mean)
        mask = obs["dof_mask"]
        log_prob = masked_gaussian_log_prob(actions.float(), mean, std, mask)
        entropy = masked_gaussian_entropy(std, mask)
        return log_prob, entropy, value, mean, std

    def evaluate(
        self, obs: Obs, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """obs, actions (E,D) -> log_prob (E,), entropy (E,), value (E,); padded dofs excluded."""
        log_prob, entropy, value, _, _ = self.evaluate_with_dist(obs, actions)
        return log_prob, entropy, value
