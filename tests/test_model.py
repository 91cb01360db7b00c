"""The dual-stream MoT: shapes, variants, masks by gradients, AdaLN-Zero init, closed-form costs."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fpjax import model as M
from fpjax import model_cost as MC
from fpjax import nn

CFG = M.PRESETS["tiny"]
ACTION_ONLY = dataclasses.replace(CFG, video=False)
# Jitted once per (cfg, mask): eager op-by-op dispatch compiles every small op on CPU and is slower.
apply = jax.jit(M.apply, static_argnames=("cfg", "mask_mode"))


def make_inputs(cfg, B=2, seed=0):
    rng = np.random.default_rng(seed)
    h, w = cfg.latent_hw

    def r(*shape, scale=1.0):
        return jnp.asarray(scale * rng.standard_normal(shape), jnp.float32)

    state = (2.0 * rng.standard_normal((B, 25))).astype(np.float32)
    state[:, 12:16] = [1.0, 0.0, 0.0, 0.0]
    return dict(
        cond_latent=r(B, h, w, cfg.latent_channels),
        noisy_video=r(B, cfg.future_frames, h, w, cfg.latent_channels),
        t_video=jnp.asarray(rng.random(B), jnp.float32),
        state_goal=jnp.asarray(state),
        speed_cmd=jnp.asarray(3.0 + rng.random(B), jnp.float32),
        prev_ctrl=r(B, 8, 3, scale=3.0),
        prev_use=jnp.asarray([True, False] * (B // 2)),
        noisy_action=r(B, 5, 3),
        t_action=jnp.asarray(rng.random(B), jnp.float32),
    )


def randomize(params, seed=1, scale=0.2):
    """Moves every leaf off its init: AdaLN-Zero gates and zero heads would hide all dependencies."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: x + scale * rng.standard_normal(x.shape).astype(np.float32), params)


@pytest.fixture(scope="module")
def params():
    return randomize(M.init(jax.random.PRNGKey(0), CFG))


def test_shapes_jit_and_action_only_variant(params):
    x = make_inputs(CFG)
    v_video, v_action = apply(params, CFG, **x)
    assert v_video.shape == (2, 2, 6, 10, 16) and v_action.shape == (2, 5, 3)
    assert bool(jnp.all(jnp.isfinite(v_video))) and float(jnp.abs(v_action).max()) > 1e-3

    p_ao = M.init(jax.random.PRNGKey(2), ACTION_ONLY)
    assert not any(k.startswith("video") or k == "t_embed_video" for k in p_ao)
    assert set(p_ao["blocks"]["0"]) == {"action"}
    none, a = apply(randomize(p_ao), ACTION_ONLY, **x)
    assert none is None and a.shape == (2, 5, 3)
    with pytest.raises(ValueError):
        M.attention_mask(ACTION_ONLY, "phase1")


def test_phase1_mask_matches_the_paper_token_groups():
    names = (
        ["V_c"] * CFG.n_cond + ["V"] * CFG.n_future + ["P", "S", "T_p"] + ["A"] * 5 + ["R"] * CFG.n_registers
    )
    world = {"V_c", "V", "P"}
    mask = M.attention_mask(CFG, "phase1")
    assert mask.shape == (len(names),) * 2
    for i, qi in enumerate(names):
        for j, kj in enumerate(names):
            assert mask[i, j] == ((qi not in world) or (kj in world)), (qi, kj)
    assert M.attention_mask(CFG, "full").all()
    lay = M.layout(CFG)
    assert [names[i] for i in range(lay["A"].start, lay["A"].stop)] == ["A"] * 5


def _grads(params, x, mode, wrt):
    r = jax.random.normal(jax.random.PRNGKey(5), (2, 2, 6, 10, 16))

    def f(diff):
        v_video, _ = M.apply(params, CFG, **{**x, **diff}, mask_mode=mode)
        return jnp.sum(r * v_video)

    return jax.jit(jax.grad(f))({k: x[k] for k in wrt})


def test_phase1_video_outputs_have_zero_gradient_wrt_action_stream_inputs(params):
    x = make_inputs(CFG)
    hidden = ("noisy_action", "speed_cmd", "prev_ctrl")
    visible = ("state_goal", "cond_latent", "noisy_video", "t_video")
    g1 = _grads(params, x, "phase1", hidden + visible)
    g2 = _grads(params, x, "full", hidden + visible)
    for k in hidden:
        assert float(jnp.abs(g1[k]).max()) == 0.0, k
        assert float(jnp.abs(g2[k]).max()) > 1e-6, k  # the full mask does let them in
    for k in visible:
        assert float(jnp.abs(g1[k]).max()) > 1e-6, k

    # The non-differentiable and learned action-stream inputs do not reach the video either.
    def video(p, x):
        return apply(p, CFG, **x, mask_mode="phase1")[0]

    base = video(params, x)
    np.testing.assert_array_equal(video(params, {**x, "prev_use": ~x["prev_use"]}), base)
    # A random bump, not a constant one: the tokens are layer-normed, and a constant added to every
    # channel cancels in the norm (the full-mask change was then only float32 rounding, ~1e-6).
    rng = np.random.default_rng(7)
    bumped = {
        **params,
        "registers": params["registers"] + rng.standard_normal(params["registers"].shape).astype(np.float32),
        "prev_null": params["prev_null"] + rng.standard_normal(params["prev_null"].shape).astype(np.float32),
    }
    np.testing.assert_array_equal(video(bumped, x), base)
    assert float(jnp.abs(apply(bumped, CFG, **x)[0] - apply(params, CFG, **x)[0]).max()) > 1e-3


def test_null_embedding_replaces_previous_plan(params):
    x = make_inputs(CFG)  # prev_use = [True, False]

    def f(prev):
        return jnp.sum(M.apply(params, CFG, **{**x, "prev_ctrl": prev})[1] ** 2, axis=(1, 2))

    jac = jax.jit(jax.jacrev(f))(x["prev_ctrl"])  # (B, B, 8, 3)
    assert float(jnp.abs(jac[1]).max()) == 0.0  # sample 1 has no previous plan
    assert float(jnp.abs(jac[0, 0]).max()) > 1e-6


def test_adaln_zero_blocks_are_identity_at_init():
    p = M.init(jax.random.PRNGKey(3), CFG)
    x = make_inputs(CFG)
    v_video, v_action = apply(p, CFG, **x)
    assert float(jnp.abs(v_video).max()) == 0.0 and float(jnp.abs(v_action).max()) == 0.0
    rng = np.random.default_rng(4)
    dims = {"video": CFG.d_video, "action": CFG.d_action}
    xs = {s: jnp.asarray(rng.standard_normal((2, n, dims[s]))) for s, n in CFG.stream_sizes().items()}
    cs = {s: jnp.asarray(rng.standard_normal((2, dims[s]))) for s in CFG.streams}
    ang = jnp.zeros((CFG.n_tokens, CFG.head_dim // 2))
    mods = {s: nn.adaln(p["blocks"]["0"][s]["adaln"], c, 6) for s, c in cs.items()}  # zero-init: all 0
    out = M._block(p["blocks"]["0"], CFG, xs, mods, ang, None)
    for s in xs:
        np.testing.assert_array_equal(out[s], xs[s])


def test_patchify_layout_and_positions():
    cfg = CFG
    z = np.random.default_rng(6).standard_normal((1, 2, 6, 10, 16)).astype(np.float32)
    tok = np.asarray(M.patchify(cfg, jnp.asarray(z)))
    gh, gw = cfg.grid
    for t in range(2):
        for i in range(gh):
            for j in range(gw):
                want = z[0, t, 2 * i : 2 * i + 2, 2 * j : 2 * j + 2, :].reshape(-1)
                np.testing.assert_array_equal(tok[0, t * gh * gw + i * gw + j], want)
    np.testing.assert_array_equal(M.unpatchify(cfg, jnp.asarray(tok), 2), z)

    pos, lay = M.positions(cfg), M.layout(cfg)
    assert (pos[lay["V_c"], 0] == 0).all() and set(pos[lay["V"], 0]) == {1.0, 2.0}
    assert pos[lay["V"]][gw + 2].tolist() == [1.0, 1.0, 2.0]  # first future frame, row 1, column 2
    assert (pos[lay["P"].start :] == 0).all()


def test_bf16_parameters_run(params):
    pb = jax.tree.map(lambda a: a.astype(jnp.bfloat16), params)
    x = make_inputs(CFG)
    v32, a32 = apply(params, CFG, **x)
    v16, a16 = apply(pb, CFG, **x)
    assert v16.dtype == jnp.bfloat16 and bool(jnp.all(jnp.isfinite(v16.astype(jnp.float32))))
    rel = float(jnp.linalg.norm(a16.astype(jnp.float32) - a32) / jnp.linalg.norm(a32))
    assert rel < 0.1


@pytest.mark.parametrize(
    "cfg",
    [
        CFG,
        ACTION_ONLY,
        dataclasses.replace(CFG, ffn="gelu", qk_norm=False, d_action=24, n_registers=0),
        M.PRESETS["base"],
    ],
    ids=["tiny", "action_only", "gelu", "base"],
)
def test_param_count_closed_form_matches_tree(cfg):
    assert MC.param_count(cfg) == M.count_params(M.init(jax.random.PRNGKey(0), cfg))


def test_flops_closed_form_matches_xla_cost_analysis(params):
    x = make_inputs(CFG)
    compiled = jax.jit(lambda p, x: M.apply(p, CFG, **x)).lower(params, x).compile()
    cost = compiled.cost_analysis()
    xla = (cost[0] if isinstance(cost, list) else cost)["flops"]
    ours = MC.flops_per_step(CFG, batch=2)
    # XLA also counts element-wise work, which the matmul-only convention leaves out.
    assert ours <= xla <= 1.15 * ours


def test_base_preset_fits_the_onboard_budget():
    s = MC.summary(M.PRESETS["base"])
    assert 50e6 < s["params"] < 80e6
    assert s["orin_nx_total_ms"] < s["budget_ms"]
    assert MC.summary(M.PRESETS["tiny"])["params"] < 2e5
