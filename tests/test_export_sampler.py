"""export/torch_sampler.py: the folded Euler loop against the module-by-module reference, its kernel
count, stale folds, and the ONNX graph it gives (LayerNormalization, fewer nodes).
test_export.py checks the folded path against fpjax itself (export.torch.build folds)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from export import bench as eb  # noqa: E402
from export import onnx as eo  # noqa: E402
from export import torch as et  # noqa: E402
from fpjax.base import model_spec as ms  # noqa: E402

CFG = ms.MODEL_PRESETS["tiny"]
ENC = ms.ENCODER_PRESETS["tiny"]


@pytest.fixture(scope="module")
def bundle():
    b = et.random_bundle(CFG, ENC, steps=3, shift=ms.SAMPLE_SHIFT, seed=1)
    # torch's default init leaves nothing at zero, so every term of the sampler matters.
    return b


def _args(planner, seed=0):
    x = eo.example_inputs(planner.model_cfg, 2, seed)
    z = planner.encode(torch.from_numpy(x["depth"]))
    return [z] + [torch.from_numpy(x[k]) for k in eo.input_names(planner.model_cfg)[1:]]


@pytest.mark.parametrize("mode", ["full", "frozen"])
def test_folded_sampler_equals_the_reference_with_a_third_of_the_kernels(bundle, mode):
    torch.set_float32_matmul_precision("highest")
    p = et.build(bundle, mode=mode, return_future=True)
    args = _args(p)
    with torch.no_grad():
        got, want = p.denoise(*args), p.denoise_reference(*args)
    folded, reference = eb.count_ops(p.denoise, *args), eb.count_ops(p.denoise_reference, *args)
    kernels = {
        k: sum(n for op, n in c.items() if op not in eb.VIEW_OPS)
        for k, c in (("f", folded), ("r", reference))
    }
    for g, w in zip(got, want, strict=True):
        assert g.dtype == torch.float32
        np.testing.assert_allclose(g.numpy(), w.numpy(), rtol=2e-5, atol=2e-5)
        assert float(w.std()) > 0.1  # a real plan, not zeros
    assert kernels["f"] * 3 <= kernels["r"], kernels
    assert kernels["f"] == eb.count_kernels(p.denoise, *args)
    # The grid-fixed AdaLN is gone from the loop: no time sinusoid, one LayerNorm per modulated norm.
    assert folded["cos"] == folded["sin"] == 0 < reference["cos"]
    assert folded["native_layer_norm"] > 0 and reference["native_layer_norm"] == 0


def test_folded_half_precision_keeps_float32_state_and_agrees(bundle, monkeypatch):
    p16 = et.build(bundle, dtype=torch.float16)
    ref = et.build(bundle)
    args16, args32 = _args(p16), _args(ref)
    plain_layer_norm, norms = torch.nn.functional.layer_norm, []

    def cuda_rules_layer_norm(x, shape, weight=None, bias=None, eps=1e-5):
        # CUDA's LayerNorm refuses an input whose type differs from its affine's (the CPU's accepts
        # it), so a half graph that passes here on the CPU would fail on the GPU.
        for a in (weight, bias):
            assert a is None or a.dtype == x.dtype, f"layer_norm: input {x.dtype}, affine {a.dtype}"
        norms.append(x.dtype)
        return plain_layer_norm(x, shape, weight, bias, eps)

    monkeypatch.setattr(torch.nn.functional, "layer_norm", cuda_rules_layer_norm)
    with torch.no_grad():
        z16 = p16.denoise(*args16)[0]
        z32 = ref.denoise_reference(*args32)[0]
    assert norms and set(norms) == {torch.float32}  # every LayerNorm in float32
    assert z16.dtype == torch.float32
    assert eo.cosine(z16.numpy(), z32.numpy()) >= 0.999
    for n, b in p16.folded.named_buffers():  # constants in float32; gates and w13 scale or map fp16
        assert b.dtype == (torch.float16 if n.startswith(("gate_", "w13_")) else torch.float32), n


def test_a_stale_fold_is_refused_and_reloading_refolds(bundle):
    p = et.build(bundle)
    args = _args(p)
    with torch.no_grad():
        before = p.denoise(*args)[0]
        p.model.blocks["0"]["action"].adaln.linear.bias.add_(0.5)  # changes every step's modulation
        with pytest.raises(RuntimeError, match="weights changed since the sampler was folded"):
            p.denoise(*args)
        p.fold()
        changed = p.denoise(*args)[0]
        np.testing.assert_allclose(
            changed.numpy(), p.denoise_reference(*args)[0].numpy(), rtol=2e-5, atol=2e-5
        )
        assert not np.allclose(changed.numpy(), before.numpy(), atol=1e-3)
        p.load_state_dict(bundle["state_dict"])  # the bundle's weights again: folded afresh
        np.testing.assert_allclose(p.denoise(*args)[0].numpy(), before.numpy(), rtol=1e-6, atol=1e-6)


def test_onnx_graph_of_the_folded_sampler(bundle, tmp_path):
    x = eo.example_inputs(CFG, 1)
    p = et.build(bundle)
    folded = eo.graph_summary(eo.export(p, str(tmp_path / "f.onnx"), x))
    p.folded = None  # the module-by-module graph, for comparison
    reference = eo.graph_summary(eo.export(p, str(tmp_path / "r.onnx"), x))
    # Every modulated norm is one LayerNormalization node (the exporter prunes the last step's
    # video head and the video stream's last MLP: without the future latent nothing reads them).
    n_norms = (2 * len(CFG.streams) * CFG.n_layers + len(CFG.streams)) * 3
    assert folded["ops"]["LayerNormalization"] == n_norms - 2
    assert "LayerNormalization" not in reference["ops"]
    assert folded["nodes"] * 2 < reference["nodes"], (folded["nodes"], reference["nodes"])
    assert eo.validate(str(tmp_path / "f.onnx"), et.build(bundle), x) <= eo.ORT_ATOL


def test_half_precision_onnx_graph_runs_and_agrees(bundle, tmp_path):
    """The FP16 export (casts around every LayerNormalization, attend's float32 softmax) in onnxruntime
    against the float32 torch planner."""
    x = eo.example_inputs(CFG, 1)
    path = eo.export(et.build(bundle, dtype=torch.float16), str(tmp_path / "h.onnx"), x)
    graph = eo.graph_summary(path)
    assert graph["ops"]["LayerNormalization"] > 0 and graph["ops"]["Softmax"] == 3 * CFG.n_layers
    got = eo.run_ort(eo.ort_session(path), x)[0]
    assert eo.cosine(got, eo.run_torch(et.build(bundle), x)[0]) >= eo.FP16_MIN_COSINE
