"""Running mean/std normalisation of the observation features, with masks.

Statistics are kept as (count, mean, M2) in float64, the form in which two sets of statistics
merge exactly (Chan, Golub & LeVeque 1979):

    n = n_a + n_b,  delta = mean_b - mean_a
    mean = mean_a + delta * n_b / n
    M2   = M2_a + M2_b + delta^2 * n_a * n_b / n

``update(obs)`` is ``merge_stats(batch_stats(obs))``. To merge across torch.distributed ranks
exactly, split it there: every rank computes ``batch_stats``, all-gathers them (``pack`` /
``unpack`` turn the dict into one flat float64 tensor for that) and merges every rank's
statistics in rank order, so all ranks end with the same numbers.

Only the float features are normalised; the structure indices and masks pass through.
Everything stays on the tensors' device: no host synchronisation.
"""

from __future__ import annotations

from typing import Mapping

import torch
import torch.nn as nn

from .spaces import ENTITY_MASKS, FEATURE_KEYS, Obs, ObsSpec

Stats = tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # count (), mean (F,), M2 (F,)


def masked_moments(x: torch.Tensor, mask: torch.Tensor | None = None) -> Stats:
    """(count, mean, M2) in float64 over the valid rows of ``x``.

    x (..., F); mask (...) bool or None (all valid). Two-pass within the batch for accuracy;
    padded rows may hold any value, NaN included.
    """
    F_ = x.shape[-1]
    x = x.reshape(-1, F_).double()
    if mask is None:
        # A fill kernel, not a host-to-device copy (no sync).
        count = torch.full((), float(x.shape[0]), dtype=torch.float64, device=x.device)
        mean = x.mean(0) if x.shape[0] > 0 else x.new_zeros(F_)
        m2 = (x - mean).square().sum(0)
        return count, mean, m2
    m = mask.reshape(-1, 1)
    count = m.sum(dtype=torch.float64)
    mean = torch.where(m, x, 0.0).sum(0) / count.clamp(min=1.0)
    m2 = torch.where(m, x - mean, 0.0).square().sum(0)
    return count, mean, m2


def chan_merge(a: Stats, b: Stats) -> Stats:
    """Exact merge of two (count, mean, M2) triples. Empty sides (count 0) are fine."""
    n_a, mean_a, m2_a = a
    n_b, mean_b, m2_b = b
    n = n_a + n_b
    safe_n = n.clamp(min=1.0)
    delta = mean_b - mean_a
    mean = mean_a + delta * (n_b / safe_n)
    m2 = m2_a + m2_b + delta.square() * (n_a * n_b / safe_n)
    return n, mean, m2


class RunningMeanStd(nn.Module):
    """Running (count, mean, M2) of one feature vector of width ``dim``, as float64 buffers."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("m2", torch.zeros(dim, dtype=torch.float64))

    @property
    def var(self) -> torch.Tensor:
        """Population variance (F,), float64; 1 before any data, so an unfitted normaliser
        only clips instead of dividing by sqrt(eps)."""
        return torch.where(self.count > 0, self.m2 / self.count.clamp(min=1.0), 1.0)

    def stats(self) -> Stats:
        return self.count.clone(), self.mean.clone(), self.m2.clone()

    @torch.no_grad()
    def merge(self, count, mean, m2) -> None:
        """Fold in statistics (count, mean, M2) computed elsewhere (another batch, another rank).

        Accepts tensors or numbers on any device; merged in float64 on this module's device.
        """
        dev = self.mean.device
        other = tuple(torch.as_tensor(v, dtype=torch.float64, device=dev) for v in (count, mean, m2))
        n, mu, m2_new = chan_merge((self.count, self.mean, self.m2), other)
        # In place, so buffers keep their storage (optimisers/graphs holding them stay valid).
        self.count.copy_(n)
        self.mean.copy_(mu)
        self.m2.copy_(m2_new)

    def update(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        self.merge(*masked_moments(x, mask))

    def normalize(
        self, x: torch.Tensor, mask: torch.Tensor | None = None, clip: float = 5.0, eps: float = 1e-8
    ) -> torch.Tensor:
        """(x - mean) / sqrt(var + eps), clipped to +-clip, in x's dtype; 0 at padded rows."""
        mean = self.mean.to(x.dtype)
        std = torch.sqrt(self.var + eps).to(x.dtype)
        y = ((x - mean) / std).clamp(-clip, clip)
        if mask is not None:
            y = torch.where(mask.unsqueeze(-1), y, torch.zeros((), dtype=y.dtype, device=y.device))
        return y


class ObsNormalizer(nn.Module):
    """Masked running normalisation of every float feature of the observation dict.

    Per-entity features (body, geom, dof) count only their real entries (by body_mask,
    geom_mask, dof_mask); global and terrain count every env. Keys not in ``keys`` -- the
    structure indices and masks -- pass through untouched. ``state_dict`` holds the float64
    statistics.

    Args:
        spec: feature widths.
        clip: normalised values are clipped to +-clip (reference: 5).
        eps: added to the variance, so constant features normalise to 0 rather than blow up.
        keys: which features to normalise.
    """

    def __init__(
        self,
        spec: ObsSpec = ObsSpec(),
        clip: float = 5.0,
        eps: float = 1e-8,
        keys: tuple[str, ...] = FEATURE_KEYS,
    ) -> None:
        super().__init__()
        dims = spec.feature_dims()
        self.keys = tuple(keys)
        self.clip = clip
        self.eps = eps
        self.rms = nn.ModuleDict({k: RunningMeanStd(dims[k]) for k in self.keys})

    def _mask(self, obs: Mapping[str, torch.Tensor], key: str) -> torch.Tensor | None:
        mask_key = ENTITY_MASKS.get(key)
        return None if mask_key is None else obs[mask_key]

    def batch_stats(self, obs: Mapping[str, torch.Tensor]) -> dict[str, Stats]:
        """(count, mean, M2) of this batch's valid entries, per key. Does not change state."""
        return {k: masked_moments(obs[k], self._mask(obs, k)) for k in self.keys}

    def merge_stats(self, stats: Mapping[str, Stats]) -> None:
        """Fold in per-key (count, mean, M2), e.g. another rank's ``batch_stats``."""
        for k, (count, mean, m2) in stats.items():
            self.rms[k].merge(count, mean, m2)

    def stats(self) -> dict[str, Stats]:
        """Copies of the running (count, mean, M2), per key."""
        return {k: self.rms[k].stats() for k in self.keys}

    @torch.no_grad()
    def update(self, obs: Mapping[str, torch.Tensor]) -> None:
        """Add this batch's valid entries to the running statistics."""
        self.merge_stats(self.batch_stats(obs))

    def normalize(self, obs: Mapping[str, torch.Tensor]) -> Obs:
        """A new dict: normalised, clipped features (0 at padded entries); other keys as given."""
        out = dict(obs)
        for k in self.keys:
            out[k] = self.rms[k].normalize(obs[k], self._mask(obs, k), self.clip, self.eps)
        return out

    def forward(self, obs: Mapping[str, torch.Tensor]) -> Obs:
        return self.normalize(obs)

    # -- helpers for exchanging statistics (e.g. torch.distributed.all_gather) ---------------
    def pack(self, stats: Mapping[str, Stats]) -> torch.Tensor:
        """Per-key statistics -> one flat float64 tensor [count, mean..., M2...] per key in
        ``self.keys`` order."""
        parts = []
        for k in self.keys:
            count, mean, m2 = stats[k]
            parts += [count.reshape(1).double(), mean.double(), m2.double()]
        return torch.cat(parts)

    def unpack(self, flat: torch.Tensor) -> dict[str, Stats]:
        """Inverse of :meth:`pack`."""
        out: dict[str, Stats] = {}
        i = 0
        for k in self.keys:
            n = self.rms[k].mean.numel()
            out[k] = (flat[i], flat[i + 1 : i + 1 + n], flat[i + 1 + n : i + 1 + 2 * n])
            i += 1 + 2 * n
        return out
