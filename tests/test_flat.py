"""fpjax.flat and the flat training state: the layout, the optimizer on flat buffers against the
float64 numpy AdamW reference, and train.loop runs in either form agreeing and resuming each other."""

import dataclasses

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from fpjax import flat, optim
from tests import test_loop as tl
from tests import test_optim as to
from train import loop


def _mixed_tree():
    rng = np.random.default_rng(0)
    return {
        "a": rng.standard_normal((3, 4)).astype(np.float32),
        "bias": rng.standard_normal(4).astype(np.float32),
        "half": rng.standard_normal((2, 2)).astype(ml_dtypes.bfloat16),
        "count": np.arange(5, dtype=np.int32),
        "empty": np.zeros((0, 3), np.float32),
        "blocks": [rng.standard_normal((2, 3, 2)).astype(np.float32), np.float32(1.5)],
    }


def test_layout_round_trips_on_host_and_in_jit_and_puts_decayed_leaves_first():
    tree = _mixed_tree()
    lay = flat.Layout.of(tree)
    assert lay.dtypes == ("bfloat16", "float32", "int32")
    assert lay.sizes == (4, 12 + 4 + 0 + 12 + 1, 5)
    # float32: the matrices (a 12, empty 0, blocks[0] 12) first, then the bias and the scalar.
    assert lay.n_decay == (4, 24, 0)
    bufs = lay.ravel(tree)
    assert [b.dtype.name for b in bufs] == list(lay.dtypes)
    back = lay.unravel(bufs)
    for (path, x), y in zip(
        jax.tree_util.tree_flatten_with_path(tree)[0], jax.tree.leaves(back), strict=True
    ):
        assert y.shape == np.shape(x) and y.dtype == np.asarray(x).dtype, path
        np.testing.assert_array_equal(np.asarray(y, np.float64), np.asarray(x, np.float64), err_msg=str(path))
    # The decay masks cover exactly the matrices' elements.
    masks = [np.asarray(m) for m in lay.decay_masks()]
    want = lay.ravel(jax.tree.map(lambda x: np.full(np.shape(x), np.ndim(x) >= 2, np.asarray(x).dtype), tree))
    for m, w in zip(masks, want, strict=True):
        np.testing.assert_array_equal(m, np.asarray(w, np.float64) > 0)
    # Inside jit, from device arrays, the same buffers and tree.
    dev = jax.tree.map(jnp.asarray, tree)
    jbufs = jax.jit(lay.ravel)(dev)
    for b, j in zip(bufs, jbufs, strict=True):
        np.testing.assert_array_equal(np.asarray(j, np.float64), np.asarray(b, np.float64))
    jback = jax.jit(lay.unravel)(jbufs)
    for x, y in zip(jax.tree.leaves(tree), jax.tree.leaves(jback), strict=True):
        np.testing.assert_array_equal(np.asarray(y, np.float64), np.asarray(x, np.float64))
    # Moments are float32 whatever the leaf's dtype.
    assert {b.dtype.name for b in lay.ravel(tree, np.float32)} == {"float32"}
    assert hash(lay) == hash(flat.Layout.of(tree)) and lay == flat.Layout.of(tree)


def test_unravel_names_a_wrong_buffer():
    lay = flat.Layout.of({"w": np.zeros((2, 3), np.float32)})
    with pytest.raises(ValueError, match=r"buffer 0 has shape \(5,\), expected \(6,\)"):
        lay.unravel((np.zeros(5, np.float32),))
    with pytest.raises(ValueError, match="2 buffers for a layout of 1"):
        lay.unravel((np.zeros(6, np.float32), np.zeros(6, np.float32)))


def test_update_on_flat_buffers_matches_the_float64_reference():
    params = to.make_params()
    grads = to.make_grads(params, to.N_STEPS)
    lay = flat.Layout.of(params)

    @jax.jit
    def step(g, state, p):
        return optim.update(lay.ravel(g), state, p, to.CFG, to.TOTAL, decay=lay.decay_masks())

    p = tuple(jnp.asarray(b) for b in lay.ravel(params))
    state = optim.init(p, to.CFG)
    norms = []
    for g in grads:
        p, state, m = step(g, state, p)
        norms.append(float(m["grad_norm"]))
    rp, rema, rnorms, _ = to.ref_run(params, grads, to.CFG)
    got, got_ema = to.flat_np(lay.unravel(p)), to.flat_np(lay.unravel(state.ema))
    for k in rp:
        np.testing.assert_allclose(got[k], rp[k], rtol=1e-5, atol=1e-6, err_msg=k)
        np.testing.assert_allclose(got_ema[k], rema[k], rtol=1e-5, atol=1e-6, err_msg=k)
    np.testing.assert_allclose(norms, rnorms, rtol=1e-6)
    assert min(rnorms) < to.CFG.clip_norm < max(rnorms)  # clipping on some steps, not on others


def _run(run_dir, steps, flat_state, resume=False):
    cfg = loop.LoopConfig(steps=steps, batch_size=8, log_every=1, ckpt_every=2, resume=resume,
                          flat_state=flat_state)  # fmt: skip
    ocfg = dataclasses.replace(tl.OPT, weight_decay=0.5)  # decay visible in a few steps
    return loop.run(str(run_dir), cfg, ocfg, tl._loss, tl._init, tl._batch_at, {"test": True})


def _assert_close(a, b, rtol=2e-6):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=1e-7)


def test_flat_and_tree_runs_agree_and_resume_each_other(tmp_path):
    tree = _run(tmp_path / "tree", 4, flat_state=False)
    flat_run = _run(tmp_path / "flat", 4, flat_state=True)
    # `run` returns the tree form either way; the two differ only by the norm's summation order.
    assert jax.tree.structure(flat_run.params) == jax.tree.structure(tree.params)
    _assert_close(flat_run.params, tree.params)
    _assert_close(flat_run.opt, tree.opt)
    # A flat run's checkpoint is a tree checkpoint: a tree run resumes it, and the other way round.
    _run(tmp_path / "f2t", 2, flat_state=True)
    f2t = _run(tmp_path / "f2t", 4, flat_state=False, resume=True)
    _run(tmp_path / "t2f", 2, flat_state=False)
    t2f = _run(tmp_path / "t2f", 4, flat_state=True, resume=True)
    for got in (f2t, t2f):
        assert int(got.step) == 4
        _assert_close(got.params, tree.params)
        _assert_close(got.opt.ema, tree.opt.ema)


def test_weight_decay_reaches_the_matrices_only():
    """Zero gradients: AdamW's step is zero, so only decay moves a parameter, by the factor 1 - lr * wd."""
    params = to.make_params()
    lay = flat.Layout.of(params)
    c = dataclasses.replace(to.CFG, warmup_steps=0, weight_decay=0.5, clip_norm=None)
    p = tuple(jnp.asarray(b) for b in lay.ravel(params))
    zeros = tuple(jnp.zeros_like(b) for b in p)
    new, _, m = optim.update(zeros, optim.init(p, c), p, c, to.TOTAL, decay=lay.decay_masks())
    factor = 1.0 - float(m["lr"]) * 0.5
    got = to.flat_np(lay.unravel(new))
    for k, x in to.flat_np(params).items():
        want = x * factor if x.ndim >= 2 else x
        np.testing.assert_allclose(got[k], want, rtol=1e-6, err_msg=k)


def test_flat_state_default_is_trees_on_the_cpu_and_flat_elsewhere(monkeypatch):
    assert loop.LoopConfig().flat_state is None
    assert loop.uses_flat_state(None) is False  # this CPU: trees (flat measured 0.90x here)
    assert loop.uses_flat_state(True) is True and loop.uses_flat_state(False) is False
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert loop.uses_flat_state(None) is True and loop.uses_flat_state(False) is False
