"""ObsNormalizer: masked statistics, exact merges, normalisation, state dicts."""

import numpy as np
import torch

from nlimb.learn.normalizer import ObsNormalizer, RunningMeanStd, masked_moments
from nlimb.learn.spaces import ENTITY_MASKS, FEATURE_KEYS, STRUCTURE_KEYS
from nlimb.learn.synthetic import random_obs, random_structure


def make_obs(E=16, seed=0, padding_value=float("nan")):
    g = torch.Generator().manual_seed(seed)
    s = random_structure(E, 6, 9, 8, generator=g)
    return random_obs(s, generator=g, padding_value=padding_value)


def valid_rows(obs, key) -> np.ndarray:
    x = obs[key].double().numpy()
    mask_key = ENTITY_MASKS.get(key)
    if mask_key is None:
        return x.reshape(-1, x.shape[-1])
    return x[obs[mask_key].numpy()]


def test_masked_statistics_match_numpy():
    obs = make_obs()  # padded entries are NaN: they must not count
    norm = ObsNormalizer()
    norm.update(obs)
    for key in FEATURE_KEYS:
        rows = valid_rows(obs, key)
        rms = norm.rms[key]
        assert rms.count.item() == rows.shape[0]
        np.testing.assert_allclose(rms.mean.numpy(), rows.mean(0), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(rms.var.numpy(), rows.var(0), rtol=1e-10, atol=1e-12)


def test_merge_of_halves_equals_whole():
    a, b = make_obs(seed=1), make_obs(E=9, seed=2)
    whole = {k: torch.cat([a[k], b[k]]) for k in a}
    n_whole = ObsNormalizer()
    n_whole.update(whole)

    # Running updates, one half after the other.
    n_seq = ObsNormalizer()
    n_seq.update(a)
    n_seq.update(b)

    # Statistics computed elsewhere (as another rank would), merged via (count, mean, M2).
    n_merge = ObsNormalizer()
    n_merge.merge_stats(ObsNormalizer().batch_stats(a))
    stats_b = {k: tuple(t.numpy() for t in v) for k, v in ObsNormalizer().batch_stats(b).items()}
    n_merge.merge_stats(stats_b)  # numpy arrays are accepted too

    for key in FEATURE_KEYS:
        ref = n_whole.rms[key]
        rows = valid_rows(whole, key)
        for other in (n_seq, n_merge):
            r = other.rms[key]
            assert r.count.item() == ref.count.item()
            np.testing.assert_allclose(r.mean.numpy(), ref.mean.numpy(), rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(r.var.numpy(), ref.var.numpy(), rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(r.var.numpy(), rows.var(0), rtol=1e-6, atol=1e-6)


def test_merge_with_empty_sides():
    rms = RunningMeanStd(3)
    x = torch.randn(10, 3)
    rms.merge(*masked_moments(x, torch.zeros(10, dtype=torch.bool)))  # empty batch
    assert rms.count.item() == 0 and torch.all(rms.mean == 0)
    rms.update(x)
    rms.merge(0.0, torch.zeros(3), torch.zeros(3))
    np.testing.assert_allclose(rms.mean.numpy(), x.double().mean(0).numpy(), atol=1e-12)


def test_normalize_clips_masks_and_passes_structure_through():
    obs = make_obs()
    norm = ObsNormalizer(clip=5.0)
    norm.update(obs)
    out = norm.normalize(obs)
    for key in STRUCTURE_KEYS:
        assert out[key] is obs[key]
    for key in FEATURE_KEYS:
        y = out[key]
        assert y.dtype == torch.float32 and torch.isfinite(y).all()
        assert y.abs().max() <= 5.0
        mask_key = ENTITY_MASKS.get(key)
        if mask_key is not None:
            assert torch.all(y[~obs[mask_key]] == 0)
            valid = y[obs[mask_key]]
        else:
            valid = y.reshape(-1, y.shape[-1])
        # Standardised on the data it was fitted to (clipping aside).
        np.testing.assert_allclose(valid.double().mean(0).numpy(), 0.0, atol=0.1)
    # A far outlier is clipped.
    far = dict(obs)
    far["global"] = obs["global"] + 1e6
    assert torch.all(norm.normalize(far)["global"] == 5.0)


def test_constant_feature_normalises_to_zero():
    obs = make_obs(padding_value=0.0)
    obs["geom"][..., 7] = 1000.0  # density: the same for every part
    norm = ObsNormalizer()
    norm.update(obs)
    y = norm.normalize(obs)["geom"][..., 7]
    assert torch.all(y == 0)


def test_state_dict_roundtrip_and_pack():
    obs = make_obs()
    norm = ObsNormalizer()
    norm.update(obs)
    fresh = ObsNormalizer()
    fresh.load_state_dict(norm.state_dict())
    for key in FEATURE_KEYS:
        torch.testing.assert_close(fresh.normalize(obs)[key], norm.normalize(obs)[key])
    assert all(v.dtype == torch.float64 for v in norm.state_dict().values())

    stats = norm.stats()
    back = norm.unpack(norm.pack(stats))
    for key in FEATURE_KEYS:
        for x, y in zip(stats[key], back[key]):
            torch.testing.assert_close(x, y)
