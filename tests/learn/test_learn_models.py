"""ActorCritic: shapes, masking, padding invariance, bf16 autocast, torch.compile (CPU)."""

import math

import pytest
import torch

from nlimb.learn.actor_critic import ActorCritic, masked_gaussian_entropy, masked_gaussian_log_prob
from nlimb.learn.spaces import ObsSpec
from nlimb.learn.synthetic import random_obs, random_structure

ATOL = 1e-5


def small_model(**kw) -> ActorCritic:
    """The real architecture with narrower layers (fast on CPU)."""
    torch.manual_seed(0)
    args = dict(embed_dim=16, mlp_hidden=32, ff_dim=64, terrain_hidden=32, head_hidden=64)
    args.update(kw)
    return ActorCritic(**args)


def make_obs(E=6, B=6, G=9, D=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return random_obs(random_structure(E, B, G, D, generator=g), generator=g)


def garbage_like(x: torch.Tensor, seed: int) -> torch.Tensor:
    """Large values, infs and NaNs: padded slots may hold anything."""
    g = torch.Generator().manual_seed(seed)
    out = torch.randn(x.shape, generator=g) * 1e4
    flat = out.view(-1)
    flat[::7] = float("nan")
    flat[3::11] = float("inf")
    return out


def fill_padding_with_garbage(obs, seed=1):
    obs = dict(obs)
    for key, mask_key in (("body", "body_mask"), ("geom", "geom_mask"), ("dof", "dof_mask")):
        m = obs[mask_key].unsqueeze(-1)
        obs[key] = torch.where(m, obs[key], garbage_like(obs[key], seed))
    g = torch.Generator().manual_seed(seed)
    for key, mask_key in (("geom_body", "geom_mask"), ("dof_body", "dof_mask"), ("body_parent", "body_mask")):
        junk = torch.randint(-1, 50, obs[key].shape, generator=g, dtype=obs[key].dtype)
        obs[key] = torch.where(obs[mask_key], obs[key], junk)
    return obs


def insert_slots(x: torch.Tensor, positions: torch.Tensor, fill: torch.Tensor) -> torch.Tensor:
    """Insert new slots along dim 1: the result has x's slots at ``positions`` (sorted, into a
    longer axis) and ``fill`` everywhere else."""
    out = fill.clone()
    out[:, positions] = x
    return out


def pad_entities(obs, kind: str, extra: int, seed: int = 2):
    """Add ``extra`` padding slots of ``kind`` ('body' at the end; 'geom'/'dof' interleaved
    at random positions) filled with garbage. Returns new obs and the new slot of each old one."""
    g = torch.Generator().manual_seed(seed)
    feat, mask_key, idx_key = {"body": ("body", "body_mask", "body_parent"),
                               "geom": ("geom", "geom_mask", "geom_body"),
                               "dof": ("dof", "dof_mask", "dof_body")}[kind]
    E, n = obs[mask_key].shape
    n_new = n + extra
    if kind == "body":  # real bodies keep their indices (other entities refer to them)
        positions = torch.arange(n)
    else:
        positions = torch.sort(torch.randperm(n_new, generator=g)[:n]).values
    new = dict(obs)
    f = obs[feat]
    new[feat] = insert_slots(f, positions, garbage_like(torch.empty(E, n_new, f.shape[-1]), seed))
    new[mask_key] = insert_slots(obs[mask_key], positions, torch.zeros(E, n_new, dtype=torch.bool))
    junk = torch.randint(-1, 50, (E, n_new), generator=g, dtype=obs[idx_key].dtype)
    new[idx_key] = insert_slots(obs[idx_key], positions, junk)
    return new, positions


def test_shapes_and_padded_dofs_are_zero():
    model = small_model()
    obs = make_obs()
    E, D = obs["dof_mask"].shape
    actions, log_prob, value, mean, std = model.act(obs)
    assert actions.shape == mean.shape == std.shape == (E, D)
    assert log_prob.shape == value.shape == (E,)
    pad = ~obs["dof_mask"]
    assert pad.any()
    assert torch.all(mean[pad] == 0) and torch.all(actions[pad] == 0)
    assert torch.isfinite(log_prob).all() and torch.isfinite(value).all()


def test_default_model_runs():
    obs = make_obs(E=3, B=15, G=20, D=30)  # the hexapod grammar's largest design
    torch.manual_seed(0)
    mean, value = ActorCritic()(obs)
    assert mean.shape == (3, 30) and value.shape == (3,)
    assert torch.isfinite(mean).all() and torch.isfinite(value).all()


@pytest.mark.parametrize("kind,extra", [("body", 3), ("geom", 5), ("dof", 4)])
def test_padding_invariance(kind, extra):
    model = small_model()
    obs = make_obs()
    actions = torch.randn(obs["dof_mask"].shape)
    lp0, ent0, v0, mean0, _ = model.evaluate_with_dist(obs, actions)

    padded, pos = pad_entities(fill_padding_with_garbage(obs), kind, extra)
    act_p = actions
    if kind == "dof":
        act_p = insert_slots(actions, pos, garbage_like(torch.empty(padded["dof_mask"].shape), 5))
    lp1, ent1, v1, mean1, _ = model.evaluate_with_dist(padded, act_p)
    mean1 = mean1[:, pos] if kind == "dof" else mean1

    m = obs["dof_mask"]
    torch.testing.assert_close(v1, v0, atol=ATOL, rtol=0)
    torch.testing.assert_close(torch.where(m, mean1, 0), mean0, atol=ATOL, rtol=0)
    torch.testing.assert_close(lp1, lp0, atol=1e-4, rtol=0)
    torch.testing.assert_close(ent1, ent0, atol=ATOL, rtol=0)
    if kind == "dof":  # padded dofs: mean exactly 0
        assert torch.all(model(padded)[0][~padded["dof_mask"]] == 0)

    # Garbage (NaN/inf) in padded slots must not reach the gradients either.
    model.zero_grad()
    (lp1.sum() + v1.sum()).backward()
    for name, p in model.named_parameters():
        assert p.grad is None or torch.isfinite(p.grad).all(), name


def test_log_prob_and_entropy_ignore_padded_dofs():
    model = small_model(init_std=0.7)
    obs = make_obs()
    m = obs["dof_mask"]
    actions = torch.randn(m.shape)
    actions_junk = torch.where(m, actions, 1e6)
    lp, ent, _ = model.evaluate(obs, actions_junk)
    mean, _ = model(obs)
    normal = torch.distributions.Normal(mean, torch.full_like(mean, 0.7))
    ref_lp = torch.where(m, normal.log_prob(actions), 0).sum(-1)
    ref_ent = m.sum(-1) * (0.5 + 0.5 * math.log(2 * math.pi) + math.log(0.7))
    torch.testing.assert_close(lp, ref_lp, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(ent, ref_ent.float(), atol=1e-5, rtol=1e-5)
    # act(): log_prob of its own sample, over real dofs only.
    a, lp_a, _, mean_a, std_a = model.act(obs)
    torch.testing.assert_close(lp_a, masked_gaussian_log_prob(a, mean_a, std_a, m))
    torch.testing.assert_close(masked_gaussian_entropy(std_a, m), ent)


def test_empty_env_is_finite_and_isolated():
    model = small_model()
    obs = make_obs(E=4)
    empty = dict(obs)
    for k in ("body_mask", "geom_mask", "dof_mask"):
        empty[k] = obs[k].clone()
        empty[k][0] = False  # env 0: no design at all (e.g. an unused env slot)
    empty = fill_padding_with_garbage(empty)
    actions = torch.randn(obs["dof_mask"].shape)
    lp, ent, v = model.evaluate(empty, actions)
    assert torch.isfinite(lp).all() and torch.isfinite(v).all() and torch.isfinite(ent).all()
    assert lp[0] == 0 and ent[0] == 0
    lp_ref, _, v_ref = model.evaluate(obs, actions)
    torch.testing.assert_close(v[1:], v_ref[1:], atol=ATOL, rtol=0)
    torch.testing.assert_close(lp[1:], lp_ref[1:], atol=1e-4, rtol=0)
    (lp.sum() + v.sum()).backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())


def test_eval_mode_and_no_grad_match_training_mode():
    """nn.TransformerEncoderLayer has an inference fast path; ours must not change results."""
    model = small_model()
    obs = fill_padding_with_garbage(make_obs())
    mean0, v0 = model(obs)
    model.eval()
    with torch.inference_mode():
        mean1, v1 = model(obs)
    torch.testing.assert_close(mean1, mean0, atol=ATOL, rtol=0)
    torch.testing.assert_close(v1, v0, atol=ATOL, rtol=0)


def test_per_dof_log_std():
    spec = ObsSpec(max_dofs=10)
    model = small_model(spec=spec, log_std_mode="per_dof", init_std=0.5)
    obs = make_obs(D=8)
    with torch.no_grad():
        model.log_std[3] = 0.0
    _, _, _, _, std = model.act(obs)
    assert std.shape == (6, 8)
    torch.testing.assert_close(std[:, 3], torch.ones(6))
    torch.testing.assert_close(std[:, 0], torch.full((6,), 0.5))


def test_autocast_bf16_cpu():
    model = small_model()
    obs = fill_padding_with_garbage(make_obs())
    mean0, v0 = model(obs)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        actions, lp, v, mean, std = model.act(obs)
        lp2, ent, v2 = model.evaluate(obs, actions)
    for t in (actions, lp, v, mean, std, lp2, ent, v2):
        assert t.dtype == torch.float32 and torch.isfinite(t).all()
    assert torch.all(mean[~obs["dof_mask"]] == 0)
    torch.testing.assert_close(v, v0, atol=0.1, rtol=0.1)
    (lp2.sum() + v2.sum()).backward()


@pytest.mark.slow
def test_torch_compile_fullgraph():
    """No graph breaks, forward and backward, dynamic batch size. The aot_eager backend checks
    what dynamo/AOTAutograd need without inductor's CPU codegen (~45 s here); inductor was
    checked by hand to match to 1e-7."""
    model = small_model()
    compiled = torch.compile(model, fullgraph=True, backend="aot_eager")
    for E in (4, 7):
        obs = fill_padding_with_garbage(make_obs(E=E, seed=E))
        mean0, v0 = model(obs)
        mean1, v1 = compiled(obs)
        torch.testing.assert_close(mean1, mean0, atol=ATOL, rtol=0)
        torch.testing.assert_close(v1, v0, atol=ATOL, rtol=0)
        (mean1.sum() + v1.sum()).backward()
    torch._dynamo.reset()


def test_scalar_output_layer_matches_linear_with_exact_gradients():
    """The heads' float32 output layer: F.linear's value, and gradients that pass gradcheck; with a
    bf16 input it still returns float32 (what the bf16 value regression needs)."""
    from nlimb.learn.actor_critic import _ScalarLinearFP32

    torch.manual_seed(0)
    layer = torch.nn.Linear(7, 1).double()
    x = torch.randn(3, 5, 7, dtype=torch.float64, requires_grad=True)
    torch.testing.assert_close(_ScalarLinearFP32.apply(x, layer.weight, layer.bias), layer(x).squeeze(-1))
    assert torch.autograd.gradcheck(_ScalarLinearFP32.apply, (x, layer.weight, layer.bias))

    layer = torch.nn.Linear(16, 1)
    x16 = torch.randn(4, 6, 16).bfloat16().requires_grad_()
    out = _ScalarLinearFP32.apply(x16, layer.weight, layer.bias)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, layer(x16.float()).squeeze(-1), atol=1e-6, rtol=1e-6)
    out.sum().backward()
    assert x16.grad.dtype == torch.bfloat16 and layer.weight.grad.dtype == torch.float32


def test_encoder_layer_matches_the_stock_layer_with_exact_gradients():
    """The written-out attention block: the stock nn.TransformerEncoderLayer's outputs and
    gradients from the same state dict (float64, plain maths on the CPU), and its bias
    gradient passes gradcheck."""
    from nlimb.learn.actor_critic import EncoderLayer, _AddBias

    torch.manual_seed(0)
    kwargs = dict(d_model=16, nhead=4, dim_feedforward=32, dropout=0.0, activation=torch.nn.functional.elu,
                  batch_first=True, norm_first=True)
    stock = torch.nn.TransformerEncoder(torch.nn.TransformerEncoderLayer(**kwargs), 2, enable_nested_tensor=False)
    ours = torch.nn.TransformerEncoder(EncoderLayer(**kwargs), 2, enable_nested_tensor=False)
    ours.load_state_dict(stock.state_dict())
    stock.double(), ours.double()
    x = torch.randn(5, 7, 16, dtype=torch.float64)
    padding = torch.zeros(5, 7, dtype=torch.bool)
    padding[1:, 4:] = True
    padding[3, 1:] = True
    outs = []
    for enc in (stock, ours):
        out = enc(x, src_key_padding_mask=padding)
        out.square().sum().backward()
        outs.append((out, [p.grad for p in enc.parameters()]))
    torch.testing.assert_close(outs[1][0], outs[0][0])
    for g_ours, g_stock in zip(outs[1][1], outs[0][1]):
        torch.testing.assert_close(g_ours, g_stock)

    # Several envs to one attention sequence (as on a GPU): the same outputs and gradients.
    for pack in (5,):
        for layer in ours.layers:
            layer.envs_per_sequence = pack
        ours.zero_grad()
        out = ours(x, src_key_padding_mask=padding)
        out.square().sum().backward()
        torch.testing.assert_close(out, outs[0][0])
        for p, g_stock in zip(ours.parameters(), outs[0][1]):
            torch.testing.assert_close(p.grad, g_stock)

    y = torch.randn(3, 4, 6, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(_AddBias.apply, (y, bias))
    with pytest.raises(ValueError, match="key padding mask only"):
        ours(x)


def test_packed_attention_keeps_each_env_to_its_own_keys():
    """Envs joined into one attention sequence: for every pack that divides the env count,
    the result equals each env's attention alone, padded keys get no weight, and the
    packing chosen for a GPU fills the kernel's tile with whole envs."""
    from nlimb.learn.actor_critic import ATTENTION_TILE, envs_per_sequence, packed_attention

    torch.manual_seed(1)
    E, L, heads, dh = 12, 5, 2, 4
    q, k, v = (torch.randn(E, L, heads, dh, dtype=torch.float64) for _ in range(3))
    padding = torch.rand(E, L) < 0.4
    padding[:, 0] = False
    # Garbage in padded values must not reach any output.
    v = torch.where(padding[..., None, None], torch.full_like(v, 1e30), v)
    scores = torch.einsum("elhc,emhc->ehlm", q, k) / dh**0.5
    scores = scores.masked_fill(padding[:, None, None, :], float("-inf"))
    v_clean = torch.where(padding[..., None, None], 0.0, v)
    expected = torch.einsum("ehlm,emhc->elhc", scores.softmax(-1), v_clean)
    for pack in (1, 2, 3, 4, 6, 12):
        out = packed_attention(q, k, v, padding, pack)
        torch.testing.assert_close(out, expected, msg=f"pack {pack}")
    cuda = torch.device("cuda")
    assert envs_per_sequence(32768, 15, cuda) == ATTENTION_TILE // 15 == 4
    assert envs_per_sequence(30, 15, cuda) == 3  # a divisor of the env count
    assert envs_per_sequence(7, 15, cuda) == 1
    assert envs_per_sequence(32768, 15, torch.device("cpu")) == 1


def test_gpu_only_switches_are_on_with_cuda_by_default_and_never_elsewhere():
    """run.act_graph and run.pack_attention: auto and on mean on with CUDA only; off is off. A
    controller built for the CPU keeps one env to a sequence and the plain act."""
    from nlimb.engine.model import PaddedSizes
    from nlimb.learn.config import TrainConfig
    from nlimb.learn.coopt import build_controller, cuda_opt_in

    cuda, cpu = torch.device("cuda"), torch.device("cpu")
    assert cuda_opt_in("auto", cuda) and cuda_opt_in("on", cuda) and not cuda_opt_in("off", cuda)
    assert not any(cuda_opt_in(setting, cpu) for setting in ("auto", "on", "off"))
    cfg = TrainConfig()
    assert (cfg.run.act_graph, cfg.run.pack_attention) == ("auto", "auto")
    cfg.run.compile = "off"
    ppo = build_controller(cfg, PaddedSizes(links=4, bodies=4, dofs=6, geoms=5, spheres=10), num_envs=8, device=cpu)
    assert all(layer.envs_per_sequence == 1 for layer in ppo.model.encoder.layers)
    assert "act" not in vars(ppo.model)  # graphed() would set it on the instance


def test_token_packing_is_on_unless_switched_off():
    """run.pack_tokens: auto and on pack the update's tokens, off never (here on the CPU; the
    CUDA lane checks auto on a GPU, tests/engine/test_cuda.py)."""
    from nlimb.engine.model import PaddedSizes
    from nlimb.learn.config import TrainConfig
    from nlimb.learn.coopt import build_controller

    sizes = PaddedSizes(links=4, bodies=4, dofs=6, geoms=5, spheres=10)
    for setting, packs in (("auto", True), ("on", True), ("off", False)):
        cfg = TrainConfig()
        cfg.run.compile, cfg.run.pack_tokens = "off", setting
        assert build_controller(cfg, sizes, num_envs=8, device=torch.device("cpu")).pack_tokens is packs


def test_controller_with_packed_attention_matches_one_env_per_sequence():
    """The whole controller with four envs to an attention sequence (as run.pack_attention does
    on a GPU; here on the CPU's plain maths): the same means, values and gradients."""
    E, B, G, D = 12, 6, 8, 9
    g = torch.Generator().manual_seed(3)
    obs = random_obs(random_structure(E, B, G, D, generator=g), generator=g)
    torch.manual_seed(0)
    model = ActorCritic(ObsSpec(max_bodies=B, max_dofs=D), embed_dim=8, mlp_hidden=16, ff_dim=32,
                        terrain_hidden=16, head_hidden=16).double()
    obs = {k: v.double() if v.is_floating_point() else v for k, v in obs.items()}
    results = []
    for pack in (1, 4):
        for layer in model.encoder.layers:
            layer.envs_per_sequence = pack
        model.zero_grad()
        mean, value = model(obs)
        (mean.square().sum() + value.square().sum()).backward()
        results.append((mean, value, [p.grad for p in model.parameters() if p.grad is not None]))
    (m1, v1, g1), (m4, v4, g4) = results
    torch.testing.assert_close(m4, m1)
    torch.testing.assert_close(v4, v1)
    assert len(g4) == len(g1) > 10
    for a, b in zip(g4, g1):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("spare", [0, 5])
def test_packed_tokens_match_the_padded_forward(spare):
    """With a TokenPacking (run.pack_tokens: PPO's update runs the per-token layers on the real
    rows only) the means, values and every gradient are the padded forward's, with garbage in
    the padding, an env of padding only, two encoder layers, and filler rows when the capacity
    exceeds the real count."""
    from nlimb.learn.actor_critic import plan_packing

    E, B, G, D = 10, 7, 9, 12
    g = torch.Generator().manual_seed(4)
    structure = random_structure(E, B, G, D, generator=g)
    for key in ("body_mask", "geom_mask", "dof_mask"):  # env 3 is all padding
        structure[key][3] = False
    obs = fill_padding_with_garbage(random_obs(structure, generator=g))
    obs = {k: v.double() if v.is_floating_point() else v for k, v in obs.items()}
    model = small_model(spec=ObsSpec(max_bodies=B, max_dofs=D), num_layers=2).double()
    n_bodies, n_dofs = int(obs["body_mask"].sum()), int(obs["dof_mask"].sum())
    assert n_bodies < E * B and n_dofs < E * D  # there is padding to drop
    packing = plan_packing(obs["body_mask"], obs["dof_mask"], n_bodies + spare, n_dofs + spare)
    assert packing.body_rows.shape == (n_bodies + spare,) and packing.dof_rows.shape == (n_dofs + spare,)
    results = []
    for p in (None, packing):
        model.zero_grad()
        mean, value = model(obs, p)
        (mean.square().sum() + value.square().sum()).backward()
        results.append((mean, value, [q.grad for q in model.parameters() if q.grad is not None]))
    (m0, v0, g0), (m1, v1, g1) = results
    assert torch.isfinite(m1).all() and torch.isfinite(v1).all()
    torch.testing.assert_close(m1, m0)
    torch.testing.assert_close(v1, v0)
    assert len(g1) == len(g0) > 10
    for a, b in zip(g1, g0):
        torch.testing.assert_close(a, b)


def test_packing_drops_tokens_when_the_capacity_is_short():
    """The test above is not vacuous: one row short of the real count, the outputs change."""
    from nlimb.learn.actor_critic import plan_packing

    obs = make_obs(E=6, B=6, G=9, D=8, seed=5)
    model = small_model(spec=ObsSpec(max_bodies=6, max_dofs=8))
    n_bodies, n_dofs = int(obs["body_mask"].sum()), int(obs["dof_mask"].sum())
    mean0, value0 = model(obs)
    mean1, value1 = model(obs, plan_packing(obs["body_mask"], obs["dof_mask"], n_bodies - 1, n_dofs))
    assert not torch.allclose(value1, value0)


def test_layer_norm_keeps_the_autocast_dtype_only_when_asked():
    """LayerNorm with keep_autocast_dtype: float32 statistics and affine map, output rounded to
    the autocast dtype; unset, or without autocast, it is nn.LayerNorm exactly. (CPU autocast
    leaves a float32 input's layer norm in float32, as CUDA autocast does for every input.)"""
    from nlimb.learn.actor_critic import LayerNorm

    torch.manual_seed(0)
    norm = LayerNorm(16)
    with torch.no_grad():
        norm.weight.normal_()
        norm.bias.normal_()
    x = (torch.randn(5, 7, 16) * 3 + 1).requires_grad_()
    plain = torch.nn.functional.layer_norm(x, (16,), norm.weight, norm.bias, norm.eps)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        unset = norm(x)
    assert unset.dtype == torch.float32
    torch.testing.assert_close(unset, plain, rtol=0, atol=0)

    norm.keep_autocast_dtype = True
    torch.testing.assert_close(norm(x), plain, rtol=0, atol=0)  # no autocast: unchanged
    for inp in (x, x.detach().bfloat16().requires_grad_()):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = norm(inp)
        assert out.dtype == torch.bfloat16
        ref = torch.nn.functional.layer_norm(inp.float(), (16,), norm.weight, norm.bias, norm.eps)
        torch.testing.assert_close(out, ref.bfloat16(), rtol=0, atol=0)
        norm.zero_grad()
        out.float().square().sum().backward()
        assert norm.weight.grad.dtype == torch.float32 and inp.grad.dtype == inp.dtype
        assert torch.isfinite(norm.weight.grad).all() and norm.weight.grad.abs().sum() > 0


def test_bf16_norms_give_a_bf16_residual_stream_and_the_same_outputs():
    """keep_norms_in_autocast_dtype: under autocast the encoder sees bf16 tokens; means and
    values stay float32 and close to the float32 model's, padded and packed alike; every
    parameter still gets a gradient; the state dict is unchanged."""
    from nlimb.learn.actor_critic import LayerNorm, plan_packing

    model = ActorCritic(ObsSpec(max_bodies=15, max_dofs=30))
    keys = set(model.state_dict())
    norms = [m for m in model.modules() if isinstance(m, LayerNorm)]
    assert len(norms) == 7 and not any(m.keep_autocast_dtype for m in norms)  # 5 embedding, 2 encoder
    obs = fill_padding_with_garbage(make_obs(E=32, B=15, G=18, D=30))
    with torch.no_grad():
        mean0, v0 = model(obs)
    seen = []
    hook = model.encoder.layers[0].register_forward_pre_hook(lambda mod, args: seen.append(args[0].dtype))
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        model(obs)
    hook.remove()
    assert seen == [torch.float32]  # unset: the float32 position tables promote the tokens, as before
    model.keep_norms_in_autocast_dtype(True)
    assert all(m.keep_autocast_dtype for m in norms) and set(model.state_dict()) == keys
    seen.clear()
    hook = model.encoder.layers[0].register_forward_pre_hook(lambda mod, args: seen.append(args[0].dtype))
    packing = plan_packing(obs["body_mask"], obs["dof_mask"], int(obs["body_mask"].sum()), int(obs["dof_mask"].sum()))
    try:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            mean, value = model(obs)
            mean_p, value_p = model(obs, packing)
    finally:
        hook.remove()
    assert seen == [torch.bfloat16]  # the packed path calls forward_packed, not the hook
    for out, ref in ((mean, mean0), (value, v0), (mean_p, mean0), (value_p, v0)):
        assert out.dtype == torch.float32
        torch.testing.assert_close(out, ref, rtol=0.05, atol=0.05 * ref.abs().max().item())
    (mean.square().sum() + value.square().sum()).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None and n != "log_std"]
    assert not missing, missing


def test_build_controller_sets_bf16_norms_from_the_run_switch():
    """run.bf16_norms: auto (the default) and on keep the norms in the autocast dtype, off does not."""
    from types import SimpleNamespace

    from nlimb.learn.actor_critic import LayerNorm
    from nlimb.learn.config import TrainConfig
    from nlimb.learn.coopt import build_controller

    for setting, expected in (("auto", True), ("on", True), ("off", False)):
        cfg = TrainConfig()
        cfg.run.bf16_norms = setting
        model = build_controller(cfg, SimpleNamespace(bodies=6, dofs=8), 4, torch.device("cpu")).model
        norms = [m for m in model.modules() if isinstance(m, LayerNorm)]
        assert len(norms) == 7 and {m.keep_autocast_dtype for m in norms} == {expected}, setting
        assert model.norms_keep_autocast_dtype is expected
