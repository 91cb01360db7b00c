"""Export: the torch twin against fpjax (full, frozen, action-only, Phase-1 mask), the name map and the
shape table against both trees, strict loading and refusals, ONNX against torch, fp16, host math
against fpjax, the onboard runtime."""

import dataclasses
import json
import shutil

import jax
import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")
# One thread: these tiny graphs gain nothing from two, and spinning OpenMP threads on a shared CPU
# made every small op a millisecond.
torch.set_num_threads(1)

from export import names, spec  # noqa: E402
from export import onnx as eo  # noqa: E402
from export import torch as et  # noqa: E402
from export.bench import d455_frame  # noqa: E402
from export.runtime import OnboardPlanner, OrtBackend, PlannerInputError, RuntimeConfig, TorchBackend  # noqa: E402
from export.torch_layers import attend  # noqa: E402
from fpjax import bernstein, checkpoint, distill, flow, optim, statevec  # noqa: E402
from fpjax import model as M  # noqa: E402
from fpjax.base import cli, curve  # noqa: E402
from fpjax.base import geometry as geo  # noqa: E402
from fpjax.base import model_spec as ms  # noqa: E402
from train import loop  # noqa: E402
from train.distill import DistillTrainConfig  # noqa: E402
from train.wam import WAMTrainConfig  # noqa: E402

CFG = M.PRESETS["tiny"]
# The action-only model also carries a per-element action scale: the parity tests cover both forms.
PER_ELEMENT = tuple(x for row in ms.ACTION_SCALE_5x3 for x in row)
ACTION_ONLY = dataclasses.replace(CFG, video=False, action_scale=1.0, action_scale_5x3=PER_ELEMENT)
DCFG = distill.PRESETS["tiny"]
B = 2


def perturb(tree, seed, scale):
    """Moves every leaf off its init: zero AdaLN gates and heads would make parity trivial."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: np.asarray(x + scale * rng.standard_normal(x.shape), np.float32), tree)


def train_state(params, ema):
    """train.loop's TrainState, built from numpy (train.loop.init_state would compile per leaf shape)."""
    zeros = jax.tree.map(np.zeros_like, params)
    opt = optim.OptState(step=np.int32(7), mu=zeros, nu=zeros, ema=ema)
    z = np.int32(0)
    return loop.TrainState(np.int32(7), params, opt, np.zeros(2, np.uint32), z, z)


def write_runs(root, cfg):
    """A train.vae stats file, a phase-2 run (raw != EMA weights) and a train.distill run."""
    rng = np.random.default_rng(0)
    vae = root / "vae"
    vae.mkdir()
    mean, std = rng.normal(0, 0.5, 16).astype(np.float32), rng.uniform(0.5, 2, 16).astype(np.float32)
    (vae / "latent_stats.json").write_text(
        json.dumps({"mean": mean.tolist(), "std": std.tolist(), "count": 1})
    )
    raw, ema = (
        perturb(M.init(jax.random.key(0), cfg), 1, 0.1),
        perturb(M.init(jax.random.key(0), cfg), 2, 0.1),
    )
    wam = dataclasses.asdict(WAMTrainConfig(model=cfg, vae_run=str(vae)))
    checkpoint.save(root / "phase2", 7, train_state(raw, ema), config=wam)
    enc = perturb(distill.init(jax.random.key(3), DCFG), 4, 0.05)
    dist = dataclasses.asdict(DistillTrainConfig(encoder=DCFG, vae_run=str(vae)))
    checkpoint.save(root / "distill", 3, train_state(enc, enc), config=dist)
    return dict(root=root, raw=raw, ema=ema, enc=enc, mean=mean, std=std, cfg=cfg)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return write_runs(tmp_path_factory.mktemp("video"), CFG)


@pytest.fixture(scope="module")
def bundle(runs):
    return et.convert(runs["root"] / "phase2", runs["root"] / "distill")


def inputs_and_key(cfg, seed=5):
    """Random deployment inputs whose noise is exactly what flow.sample draws from the key."""
    key = jax.random.key(seed)
    k_a, k_v = jax.random.split(key)
    x = eo.example_inputs(cfg, B, seed)
    x["noise_action"] = np.array(jax.random.normal(k_a, (B, M.N_FREE, 3)))
    if cfg.video:
        x["noise_video"] = np.array(
            jax.random.normal(k_v, (B, cfg.future_frames, *cfg.latent_hw, cfg.latent_channels))
        )
    return x, key


# XLA at -O0 compiles these graphs about twice as fast on a CPU, with the same float32 semantics.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def run_jax(fn, *args):
    with jax.default_matmul_precision("highest"):
        return jax.device_get(jax.jit(fn).lower(*args).compile(FAST_COMPILE)(*args))


def jax_plans(r, x, key, modes):
    """fpjax's deployment path, one compile for all ``modes``: distilled encoder, standardisation, sampler."""

    def plan(depth, sg, speed, prev, valid):
        z = (distill.apply(r["enc"], DCFG, depth) - r["mean"]) / r["std"]
        kw = dict(cond_latent=z, state_goal=sg, speed_cmd=speed, prev_ctrl=prev, prev_valid=valid)
        return {m: flow.sample(r["ema"], r["cfg"], key, **kw, mode=m) for m in modes}

    return run_jax(plan, *(x[k] for k in ("depth", "state_goal", "speed_cmd", "prev_ctrl", "prev_valid")))


def check_against_jax(bundle, r, modes):
    torch.set_float32_matmul_precision("highest")
    x, key = inputs_and_key(r["cfg"])
    plans = jax_plans(r, x, key, modes)
    for mode, want in plans.items():
        got = eo.run_torch(et.build(bundle, mode=mode, return_future=r["cfg"].video), x)
        np.testing.assert_allclose(got[0], want["free"], rtol=1e-5, atol=1e-5)
        s = x["state_goal"]
        ctrl = curve.full_points(s[:, 0:3], s[:, 3:6], s[:, 6:9], got[0])
        np.testing.assert_allclose(ctrl, want["ctrl"], rtol=1e-5, atol=1e-5)
        if r["cfg"].video:
            np.testing.assert_allclose(got[1], want["future_latent"], rtol=1e-5, atol=1e-5)
        assert np.abs(want["free_norm"]).max() > 0.1  # a real, non-degenerate plan


def test_planner_matches_jax_full_and_frozen(bundle, runs):
    check_against_jax(bundle, runs, ("full", "frozen"))


def test_action_only_with_per_element_action_scale_matches_jax(tmp_path):
    r = write_runs(tmp_path, ACTION_ONLY)
    bundle = et.convert(tmp_path / "phase2", tmp_path / "distill")
    assert not any(k.startswith("model.video") for k in bundle["state_dict"])
    check_against_jax(bundle, r, ("full",))


def test_phase1_mask_forward_matches_jax(bundle, runs):
    mot = et.build(bundle).model
    rng = np.random.default_rng(0)
    x, _ = inputs_and_key(CFG)
    h, w = CFG.latent_hw
    lat = (B, h, w, CFG.latent_channels)
    f = dict(cond_latent=rng.standard_normal(lat), noisy_video=rng.standard_normal((B, 2, *lat[1:])),
             t_video=rng.random(B), noisy_action=x["noise_action"], t_action=rng.random(B))  # fmt: skip
    f = {k: np.asarray(v, np.float32) for k, v in f.items()}
    f.update(
        state_goal=x["state_goal"],
        speed_cmd=x["speed_cmd"],
        prev_ctrl=x["prev_ctrl"],
        prev_use=x["prev_valid"],
    )
    want = run_jax(lambda a: M.apply(runs["ema"], CFG, **a, mask_mode="phase1"), f)
    with torch.no_grad():
        got = mot(**{k: torch.from_numpy(np.array(v)) for k, v in f.items()}, mask_mode="phase1")
    for g, w_ in zip(got, want, strict=True):
        np.testing.assert_allclose(g.numpy(), np.asarray(w_), rtol=1e-5, atol=1e-5)


def test_from_dict_is_strict_and_the_mask_value_finite():
    assert np.isfinite(np.float16(ms.MASK_VALUE))
    saved = dataclasses.asdict(CFG)
    assert spec.from_dict(ms.ModelConfig, json.loads(json.dumps(saved)), "cfg") == CFG  # lists -> tuples
    with pytest.raises(spec.ConfigMismatchError, match="unknown fields"):
        spec.from_dict(ms.ModelConfig, {**saved, "rope_axes": 3}, "cfg")
    with pytest.raises(spec.ConfigMismatchError, match=r"missing fields \['patch'\]"):
        spec.from_dict(ms.ModelConfig, {k: v for k, v in saved.items() if k != "patch"}, "cfg")
    with pytest.raises(spec.ConfigMismatchError, match="not divisible by patch"):
        spec.from_dict(ms.ModelConfig, {**saved, "patch": [4, 4]}, "cfg")


def flat(tree):
    return {
        "/".join(str(k.key) for k in p): np.shape(v) for p, v in jax.tree_util.tree_leaves_with_path(tree)
    }


def test_name_map_matches_both_trees():
    for cfg in (CFG, ACTION_ONLY, dataclasses.replace(CFG, ffn="gelu", qk_norm=False)):
        assert ms.model_shapes(cfg) == flat(M.init(jax.random.key(0), cfg))
        planner = et.Planner(cfg, DCFG, steps=1, shift=1.0)
        sd = {k: tuple(v.shape) for k, v in planner.state_dict().items()}
        mapped = {e.torch_key: e.shape for e in names.name_map(cfg, DCFG)}
        assert sd == mapped | {"latent_mean": (16,), "latent_std": (16,)}
    assert ms.encoder_shapes(DCFG) == flat(distill.init(jax.random.key(0), DCFG))


def export_cli(module, argv):
    """``python -m export.torch`` / ``export.onnx`` with ``argv``, in this process."""
    cls = {et: et.TorchExportConfig, eo: eo.OnnxExportConfig}[module]
    return cli.run_main(module.main, cls, module.PRESETS, prog=module.__name__, argv=argv)


def edited_copy(src, dst, edit):
    shutil.copytree(src, dst)
    step = names.resolve_step_dir(dst)
    cfg = json.loads((step / "config.json").read_text())
    edit(cfg)
    (step / "config.json").write_text(json.dumps(cfg))
    return dst


def test_cli_strict_load_and_refusals(runs, bundle, tmp_path, capsys):
    root, out = runs["root"], tmp_path / "fp.pt"
    export_cli(et, [f"--ckpt={root / 'phase2'}", f"--distill={root / 'distill'}", f"--out={out}"])
    assert "wrote" in capsys.readouterr().out
    planner = et.load(out)
    assert planner.steps == 3 and planner.mode == "full"
    for k, v in runs["ema"]["blocks"]["1"]["video"]["attn"]["qkv"].items():  # EMA, not the raw weights
        np.testing.assert_array_equal(planner.state_dict()[f"model.blocks.1.video.attn.qkv.{k}"].numpy(), v)
    raw = et.convert(root / "phase2", root / "distill", weights="raw")["state_dict"]
    np.testing.assert_array_equal(raw["model.state_in.weight"].numpy(), runs["raw"]["state_in"]["weight"])

    broken = dict(
        bundle, state_dict={k: v for k, v in bundle["state_dict"].items() if k != "model.prev_null"}
    )
    with pytest.raises(RuntimeError, match="prev_null"):  # strict=True
        et.build(broken)
    wider = edited_copy(root / "phase2", tmp_path / "wider", lambda c: c["model"].update(d_action=48))
    with pytest.raises(spec.ConfigMismatchError, match="do not match the config"):
        et.convert(wider, root / "distill")
    newer = edited_copy(root / "phase2", tmp_path / "newer", lambda c: c["model"].update(rope_axes=3))
    with pytest.raises(SystemExit, match="refused.*unknown fields"):
        export_cli(et, [f"--ckpt={newer}", f"--distill={root / 'distill'}", f"--out={tmp_path / 'x.pt'}"])
    with pytest.raises(spec.ConfigMismatchError, match="not the 'small' preset"):
        et.convert(root / "phase2", root / "distill", preset="small")
    other = edited_copy(root / "distill", tmp_path / "other", lambda c: c.update(vae_run=str(tmp_path)))
    with pytest.raises(spec.ConfigMismatchError, match="distilled from the VAE"):
        et.convert(root / "phase2", other)
    mcfg, ones = planner.model_cfg, np.ones(16)
    for enc, std, msg in ((ms.DistillConfig(latent_channels=8), ones, "latent_channels=8"),
                          (ms.DistillConfig(widths=(4, 8, 8)), ones, r"grid \(12, 20\)"),
                          (ms.DistillConfig(), -ones, "std must be > 0")):  # fmt: skip
        with pytest.raises(spec.ConfigMismatchError, match=msg):
            spec.check_compatible(mcfg, enc, np.zeros(16), std)
    assert not (tmp_path / "x.pt").exists()


def test_the_sampler_is_the_runs(runs, tmp_path):
    root = runs["root"]

    def two_steps(c):  # the run's config.json: 2 Euler steps on a shifted grid
        c.update(sample_steps=2, sample_shift=2.0)

    run = edited_copy(root / "phase2", tmp_path / "two", two_steps)
    bundle = et.convert(run, root / "distill")
    assert bundle["sampler"] == {"steps": 2, "shift": 2.0, "mode": "full"}
    planner = et.build(bundle)
    assert planner.steps == 2 and planner.grid == pytest.approx(flow.sigma_grid(2, 2.0).tolist())
    out = tmp_path / "fp.pt"
    export_cli(et, [f"--ckpt={run}", f"--distill={root / 'distill'}", f"--out={out}", "--steps=4"])
    assert et.load(out).steps == 4 and et.load(out).shift == 2.0  # an explicit flag still wins
    # A run saved before sample_shift existed sampled on the uniform grid; one without sample_steps
    # has no sampler to take, so it needs --steps.
    old = edited_copy(root / "phase2", tmp_path / "old", lambda c: c.pop("sample_shift"))
    assert et.convert(old, root / "distill")["sampler"]["shift"] == flow.SAMPLE_SHIFT
    bare = edited_copy(run, tmp_path / "bare", lambda c: c.pop("sample_steps"))
    with pytest.raises(spec.ConfigMismatchError, match="no sample_steps: pass --steps"):
        et.convert(bare, root / "distill")
    sampler = et.convert(bare, root / "distill", steps=3)["sampler"]
    assert sampler == {"steps": 3, "shift": 2.0, "mode": "full"}


def test_onnx_matches_torch_fp16_and_finite_constants(bundle, tmp_path, capsys):
    model = tmp_path / "fp.pt"
    et.save(bundle, model)
    argv = [f"--model={model}", f"--out={tmp_path / 'fp.onnx'}", "--future=true", "--batch=2"]
    report = export_cli(eo, argv)
    assert report["ort_max_abs_diff"] <= 1e-4
    graph = onnx.load(tmp_path / "fp.onnx")
    assert min(o.version for o in graph.opset_import if o.domain in ("", "ai.onnx")) >= 17
    assert [o.name for o in graph.graph.output] == ["free", "future_latent"]
    x, _ = inputs_and_key(CFG)
    assert eo.fp16_cosine(bundle, x) >= 0.999
    p16 = et.build(bundle, dtype=torch.float16)
    z = p16.encode(torch.from_numpy(x["depth"]))
    args = [torch.from_numpy(x[k]) for k in eo.INPUTS[1:]]
    assert z.dtype == torch.float32 and p16.denoise(z, *args)[0].dtype == torch.float32  # fp32 Euler state
    # A fully masked row of the fp16 attention softmaxes to a uniform row, not NaN.
    q = torch.randn(1, 4, 2, 8, dtype=torch.float16)
    o = attend(q, q, q, torch.zeros(4, 4, dtype=torch.bool))
    assert torch.isfinite(o).all()
    H, F = onnx.helper, onnx.TensorProto.FLOAT
    graph = H.make_graph(
        [H.make_node("Add", ["x", "m"], ["y"])], "g", [H.make_tensor_value_info("x", F, [1])],
        [H.make_tensor_value_info("y", F, [1])], [onnx.numpy_helper.from_array(np.float32([-np.inf]), "m")],
    )  # fmt: skip
    onnx.save(H.make_model(graph, opset_imports=[H.make_opsetid("", 17)]), tmp_path / "bad.onnx")
    with pytest.raises(ValueError, match="non-finite"):
        eo.check_graph(str(tmp_path / "bad.onnx"))


def test_host_math_matches_fpjax():
    rng = np.random.default_rng(0)
    ctrl, t = rng.normal(0, 2, (3, 8, 3)), np.linspace(0, 1.6, 9)
    p0, v0, a0, free = (rng.normal(size=s) for s in ((3, 3), (3, 3), (3, 3), (3, 5, 3)))
    q = rng.normal(size=(3, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    world = [rng.normal(0, 3, (3, 3)) for _ in range(7)]
    pts, yaw = rng.normal(size=(3, 8, 3)), rng.uniform(-3, 3, 3)
    want = run_jax(
        lambda: dict(
            deriv=[bernstein.derivative(ctrl, t, r) for r in range(4)],
            full=bernstein.full_points(p0, v0, a0, free),
            s=statevec.build(*world[:4], q, *world[4:]),
            ego=statevec.world_to_ego_points(pts, world[0], yaw),
        )
    )
    for r in range(4):
        np.testing.assert_allclose(curve.derivative(ctrl, t, r), want["deriv"][r], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(curve.full_points(p0, v0, a0, free), want["full"], atol=1e-6)
    np.testing.assert_allclose(geo.state_goal(*world[:4], q, *world[4:]), want["s"], rtol=1e-5, atol=1e-5)
    ego = geo.world_to_ego_points(pts, world[0], yaw)
    np.testing.assert_allclose(ego, want["ego"], atol=1e-5)
    np.testing.assert_allclose(geo.ego_to_world_points(ego, world[0], yaw), pts, atol=1e-12)


class Spy:
    """A backend recording its inputs around a real one."""

    def __init__(self, inner):
        self.inner, self.model_cfg, self.calls = inner, inner.model_cfg, []

    def __call__(self, inputs):
        self.calls.append(inputs)
        return self.inner(inputs)


def test_runtime_loop_bookkeeping_and_bad_input(bundle, tmp_path):
    eo.export(et.build(bundle), str(tmp_path / "fp.onnx"), eo.example_inputs(et.build(bundle).model_cfg))
    spy = Spy(TorchBackend(et.build(bundle)))
    rt, rt_ort = OnboardPlanner(spy), OnboardPlanner(OrtBackend(str(tmp_path / "fp.onnx")))
    raw = d455_frame()
    yaw = 0.7
    q = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    pos, vel, goal = np.array([1.0, 2.0, 1.5]), np.array([2.0, 1.0, 0.0]), np.array([30.0, 20.0, 1.5])
    plan = rt.plan(0.0, raw, pos, vel, q, goal, 3.0)
    assert plan.ctrl_world.shape == (8, 3) and not spy.calls[0]["prev_valid"][0]
    np.testing.assert_allclose(
        rt_ort.plan(0.0, raw, pos, vel, q, goal, 3.0).ctrl_world, plan.ctrl_world, atol=1e-4
    )
    ref = rt.reference(0.0)
    np.testing.assert_allclose(ref.pos, pos, atol=1e-9)
    np.testing.assert_allclose(ref.vel, vel, atol=1e-6)  # b0..b2 pin the measured state
    assert ref.yaw == pytest.approx(np.arctan2(vel[1], vel[0]))
    pos2 = pos + 0.1 * vel
    plan2 = rt.plan(0.1, raw, pos2, vel, q, goal, 3.0)
    x2 = spy.calls[-1]
    assert x2["prev_valid"][0]
    prev_want = geo.world_to_ego_points(plan.ctrl_world, pos2, np.asarray(yaw))
    np.testing.assert_allclose(x2["prev_ctrl"][0], prev_want, atol=1e-5)
    a_exec = curve.derivative(plan.ctrl_world, [0.1], 2)[0]
    np.testing.assert_allclose(x2["state_goal"][0, 6:9], geo.world_to_ego_vec(a_exec, yaw), atol=1e-5)
    assert plan2.t0 == 0.1 and rt.reference(5.0).pos.shape == (3,)
    rt.plan(2.0, raw, pos2, vel, q, goal, 3.0)
    assert not spy.calls[-1]["prev_valid"][0]  # the last plan is too old to condition on

    bad = [
        (dict(raw_depth=raw[:, :640]), "shape"),
        (dict(raw_depth=raw.astype(np.int32)), "dtype"),
        (dict(raw_depth=raw.astype(np.float64)), "dtype"),
        (dict(raw_depth=list(raw)), "numpy array"),
        (dict(pos=[np.nan, 0, 0]), "pos is not finite"),
        (dict(vel=[0, 0]), r"vel must have shape \(3,\)"),
        (dict(quat=[0, 0, 0, 0]), "zero norm"),
        (dict(goal=[np.inf, 0, 0]), "goal is not finite"),
        (dict(speed_cmd=-1.0), "speed_cmd must be >= 0"),
        (dict(speed_cmd=float("nan")), "speed_cmd is not finite"),
    ]
    good = dict(t=3.0, raw_depth=raw, pos=pos, vel=vel, quat=q, goal=goal, speed_cmd=3.0)
    for change, msg in bad:
        with pytest.raises(PlannerInputError, match=msg):
            rt.plan(**(good | change))
    metres = rt.preprocess(raw.astype(np.float32) / 1000.0)
    np.testing.assert_allclose(metres, rt.preprocess(raw), rtol=1e-6)


def test_runtime_clamps_speed_and_flags_blind_frames(bundle):
    """speed_cmd=1e6 once put the control points 350 km away: it is clamped to the trained range (the
    plan equals the one at the range's top, same noise) and flagged; an all-invalid frame is flagged."""
    spy = Spy(TorchBackend(et.build(bundle)))
    raw = d455_frame()
    q = np.array([1.0, 0, 0, 0])
    pos, vel, goal = np.zeros(3), np.array([3.0, 0, 0]), np.array([30.0, 0, 1.5])
    hi = RuntimeConfig().speed_range[1]
    fast = OnboardPlanner(spy).plan(0.0, raw, pos, vel, q, goal, 1e6)
    assert spy.calls[-1]["speed_cmd"][0] == hi
    assert any("clamped to the trained range" in w for w in fast.warnings)
    top = OnboardPlanner(spy).plan(0.0, raw, pos, vel, q, goal, hi)
    np.testing.assert_array_equal(fast.ctrl_world, top.ctrl_world)
    assert top.warnings == ()
    assert np.max(np.abs(fast.ctrl_world - pos)) < 2 * hi * et.build(bundle).model_cfg.horizon_s
    blind = OnboardPlanner(spy).plan(0.0, np.zeros_like(raw), pos, vel, q, goal, 3.0)
    assert any("0.0 % valid pixels" in w for w in blind.warnings)
    with pytest.raises(ValueError, match="speed_range"):
        RuntimeConfig(speed_range=(5.0, 1.0))


def test_onboard_runtime_imports_without_jax():
    """The Jetson side needs numpy, opencv and torch/onnxruntime only: importing it must not pull JAX."""
    import subprocess
    import sys

    mods = "export.runtime, fpjax.base.depth_preprocess, fpjax.base.mcap_shards, fpjax.base.cli"
    code = f"import sys, {mods}; assert 'jax' not in sys.modules; print('OK')"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.stdout.strip() == "OK", res.stderr[-2000:]
