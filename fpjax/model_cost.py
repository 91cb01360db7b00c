"""Closed-form size and cost of the MoT (fpjax.model), and the Jetson Orin NX latency estimate.

``param_count(cfg)`` is written out from the layer shapes (the tests check it against the real
parameter tree); ``flops_per_step(cfg, batch)`` counts 2 FLOPs per multiply-add of every matmul in one
model evaluation, i.e. one denoising step (linears, attention scores and values, time MLPs, AdaLN);
element-wise work (norms, softmax, RoPE, activations) is left out, as in the usual MFU convention.

Orin NX estimate (a planning roofline, not a measurement). Orin NX 16 GB in the "Super" power mode:
an Ampere GPU with 32 tensor cores at 1.173 GHz, 256 dense FP16 FLOPs per tensor core per clock, so
9.6 TFLOP/s peak, and 102.4 GB/s LPDDR5. Per step we take the larger of compute time at
``compute_eff`` of peak and weight-read time (FP16) at ``memory_eff`` of bandwidth, plus a fixed
per-layer launch overhead; the paper's 18 ms budget also pays for the distilled encoder (1.5 ms).
"""

from __future__ import annotations

from fpjax import model as M
from fpjax.base.hardware import ORIN_NX_BYTES_PER_S, ORIN_NX_FP16_FLOPS

PAPER_BUDGET_MS = 18.0
DISTILLED_ENCODER_MS = 1.5


def _linear(d_in: int, d_out: int, bias: bool = True) -> int:
    return d_in * d_out + (d_out if bias else 0)


def _stream_block_params(cfg: M.ModelConfig, d: int) -> int:
    a, f = cfg.n_heads * cfg.head_dim, cfg.hidden(d)
    n = _linear(d, 6 * d) + _linear(d, 3 * a) + _linear(a, d)
    n += 2 * cfg.head_dim if cfg.qk_norm else 0
    n += 3 * d * f if cfg.ffn == "swiglu" else _linear(d, f) + _linear(f, d)
    return n


def _time_embed_params(cfg: M.ModelConfig, d: int) -> int:
    return _linear(cfg.time_freq_dim, d) + _linear(d, d)


def param_count(cfg: M.ModelConfig) -> int:
    da, P = cfg.d_action, cfg.patch_dim
    n = _time_embed_params(cfg, da) + _linear(M.STATE_DIM, da) + _linear(1, da)
    n += _linear(3 * M.N_PREV, da) + da + _linear(3, da) + M.N_FREE * da + cfg.n_registers * da
    n += _linear(da, 2 * da) + _linear(da, 3)  # action head
    n += cfg.n_layers * _stream_block_params(cfg, da)
    if cfg.video:
        dv = cfg.d_video
        n += _linear(P, dv) + 2 * dv + _time_embed_params(cfg, dv)
        n += _linear(dv, 2 * dv) + _linear(dv, P)  # video head
        n += cfg.n_layers * _stream_block_params(cfg, dv)
    else:
        n += _linear(P, da)
    return n


def flops_per_step(cfg: M.ModelConfig, batch: int = 1) -> int:
    """Matmul FLOPs of one forward evaluation (one Euler step) for ``batch`` samples."""
    a, sizes = cfg.n_heads * cfg.head_dim, cfg.stream_sizes()
    dims = {"video": cfg.d_video, "action": cfg.d_action}
    macs = 0
    for s, n_tok in sizes.items():
        d, f = dims[s], cfg.hidden(dims[s])
        ffn = 3 * d * f if cfg.ffn == "swiglu" else 2 * d * f
        per_layer = n_tok * (3 * d * a + a * d + ffn) + 6 * d * d  # + AdaLN on one vector
        macs += cfg.n_layers * per_layer
        macs += cfg.time_freq_dim * d + d * d + 2 * d * d  # time MLP and head AdaLN
    N = sum(sizes.values())
    macs += cfg.n_layers * 2 * N * N * a  # q k^T and attention-weighted values
    da = cfg.d_action
    macs += (M.STATE_DIM + 1 + 3 * M.N_PREV + 3 * M.N_FREE) * da + M.N_FREE * da * 3
    if cfg.video:
        macs += (cfg.n_cond + cfg.n_future) * cfg.patch_dim * cfg.d_video  # patch embedding
        macs += cfg.n_future * cfg.d_video * cfg.patch_dim  # video head
    else:
        macs += cfg.n_cond * cfg.patch_dim * da
    return 2 * macs * batch


def time_conditioning_flops(cfg: M.ModelConfig, batch: int = 1) -> int:
    """The part of `flops_per_step` that depends only on the flow times (time MLPs, every AdaLN): a
    constant per step of a fixed sampler grid, which the exported planner folds away."""
    dims = {"video": cfg.d_video, "action": cfg.d_action}
    macs = sum(
        cfg.n_layers * 6 * d * d + cfg.time_freq_dim * d + 3 * d * d for d in (dims[s] for s in cfg.streams)
    )
    return 2 * macs * batch


def orin_nx_latency_ms(
    cfg: M.ModelConfig,
    steps: int = 3,
    *,
    compute_eff: float = 0.25,
    memory_eff: float = 0.6,
    launch_ms_per_layer: float = 0.1,
) -> float:
    """Roofline estimate of a ``steps``-step plan at batch 1 in FP16 (see the module docstring)."""
    compute_s = flops_per_step(cfg, 1) / (compute_eff * ORIN_NX_FP16_FLOPS)
    memory_s = 2 * param_count(cfg) / (memory_eff * ORIN_NX_BYTES_PER_S)
    return steps * (1e3 * max(compute_s, memory_s) + launch_ms_per_layer * cfg.n_layers)


def summary(cfg: M.ModelConfig, steps: int = 3) -> dict[str, float]:
    """Parameters, FLOPs per step and the Orin NX estimate next to the paper's budget."""
    plan_ms = orin_nx_latency_ms(cfg, steps)
    return {
        "params": param_count(cfg),
        "tokens": cfg.n_tokens,
        "gflops_per_step": flops_per_step(cfg, 1) / 1e9,
        "orin_nx_plan_ms": plan_ms,
        "orin_nx_total_ms": plan_ms + DISTILLED_ENCODER_MS,
        "budget_ms": PAPER_BUDGET_MS,
    }
