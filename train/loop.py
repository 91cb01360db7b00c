"""One data-parallel training loop shared by every entry point.

`make_train_step(loss_fn, optim_cfg, ...)` builds `train_step(state, batch) -> (state, metrics)`: one
`jax.jit` over a 1-D `jax.make_mesh` of every device, the batch sharded on its leading axis, the
parameters and optimizer state replicated. It also runs on a single CPU device.

Determinism: the step's randomness is `fold_in(state.key, state.step)`, and batches come from a
sampler indexed by the step, so a run resumed from a checkpoint continues exactly (2 + 2 steps = 4).

Non-finite guard: a step whose loss or gradient norm is not finite leaves parameters and optimizer
state untouched, increments `skipped`, and `run` stops with a clear error once `max_nonfinite` in a row
are seen at a log step (the streak is read only there, so the host never waits on the device between).

Time caps: with `max_minutes`, the learning-rate schedule's length (`schedule_steps`, the traced third
argument of the step) is refitted at every log step to the step the cap will end on, at the rate
measured since compilation, so a run stopped by its cap has decayed its learning rate to the floor
instead of stopping at the peak of a schedule sized for `steps`. A resume fits its own cap afresh.

`loss_fn(params, batch, key) -> (loss, aux_metrics)` is pure; params arrive in the compute dtype.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from fpjax import checkpoint, flat, optim
from fpjax.base import cli
from fpjax.mesh import DATA_AXIS, data_mesh

COMPUTE_DTYPES = ("float32", "bfloat16", "float16")


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    steps: int = 1000  # optimizer steps in all (a resumed run continues up to this)
    batch_size: int = 32  # global batch over all devices and processes
    seed: int = 0  # parameter init, step randomness and batch order
    compute_dtype: str = "float32"  # or "bfloat16": master weights stay float32
    log_every: int = 10  # steps between metrics lines (and host reads of the device)
    ckpt_every: int = 500  # steps between checkpoints (the last step always saves one)
    keep_ckpts: int = 3  # newest checkpoints kept
    max_nonfinite: int = 10  # stop after this many non-finite steps in a row
    resume: bool = False  # an existing run directory is refused unless resume or overwrite
    overwrite: bool = False  # delete an existing run directory and start afresh
    max_minutes: float = 0.0  # > 0: checkpoint and stop at the first log step past this wall time
    fit_schedule: bool = True  # with max_minutes: the LR schedule ends where the cap will stop the run
    # Carry params, moments and EMA as one flat buffer per dtype (fpjax.flat) inside the loop: a few
    # step arguments instead of ~4 per parameter array, one optimizer pass, but the gradient's
    # concatenation and the weights' slices move ~16 more bytes per parameter. Checkpoints stay trees.
    # None: flat on an accelerator, trees on the CPU (`uses_flat_state`): train.bench's step, base model,
    # batch 256, ran 1.52x faster flat on an H200 (the host's ~830 arguments per step dominate there),
    # 0.90x on a 2-core CPU (the extra bytes dominate).
    flat_state: bool | None = None

    def __post_init__(self):
        if self.steps < 0 or self.batch_size <= 0:
            raise ValueError(
                f"LoopConfig needs steps >= 0 and batch_size > 0, got steps={self.steps}, "
                f"batch_size={self.batch_size}"
            )
        low = {k: getattr(self, k) for k in ("log_every", "ckpt_every", "keep_ckpts", "max_nonfinite")}
        bad = {k: v for k, v in low.items() if v < 1}
        if bad:
            raise ValueError(f"LoopConfig needs {', '.join(f'{k} >= 1 (got {v})' for k, v in bad.items())}")
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(f"LoopConfig.compute_dtype={self.compute_dtype!r}: one of {COMPUTE_DTYPES}")
        if self.max_minutes < 0:
            raise ValueError(f"LoopConfig.max_minutes={self.max_minutes!r} must be >= 0 (0: no limit)")


def uses_flat_state(flat_state: bool | None) -> bool:
    """LoopConfig.flat_state resolved: None is flat on any backend but the CPU."""
    return jax.default_backend() != "cpu" if flat_state is None else bool(flat_state)


def validate(loop_cfg: LoopConfig, what: str = "train", optim_cfg: optim.OptimConfig | None = None) -> None:
    """The checks that need the devices, or both sections (each config checks itself when built): `run`
    calls it, and a pipeline calls it for every stage before the first one starts."""
    if optim_cfg is not None and optim_cfg.warmup_steps > loop_cfg.steps:
        # The schedule's length is loop.steps (optim.learning_rate): a longer warmup never ends.
        raise ValueError(
            f"{what}: optim.warmup_steps={optim_cfg.warmup_steps} exceeds loop.steps={loop_cfg.steps}, "
            "the length of the learning-rate schedule"
        )
    ndev = jax.device_count()
    if loop_cfg.batch_size % ndev:
        raise ValueError(
            f"{what}: batch_size={loop_cfg.batch_size} is not divisible by the {ndev} devices "
            f"(each takes an equal share)"
        )


class TrainState(NamedTuple):
    step: jax.Array
    params: Any
    opt: optim.OptState
    key: jax.Array
    nonfinite_streak: jax.Array
    skipped: jax.Array


def init_state(params, optim_cfg: optim.OptimConfig, seed: int) -> TrainState:
    zero = jnp.zeros((), jnp.int32)
    return TrainState(
        zero, params, optim.init(params, optim_cfg), jax.random.key_data(jax.random.key(seed)), zero, zero
    )


def flatten_state(state: TrainState, layout: flat.Layout) -> TrainState:
    """Tree-form state (device or host arrays) -> the flat form `make_train_step(layout=...)` steps,
    as numpy arrays on the host (replicate puts them on the devices)."""
    state = jax.tree.map(np.asarray, jax.device_get(state))
    opt = state.opt
    return state._replace(
        params=layout.ravel(state.params),
        opt=opt._replace(mu=layout.ravel(opt.mu, np.float32), nu=layout.ravel(opt.nu, np.float32),
                         ema=layout.ravel(opt.ema)),
    )  # fmt: skip


def unflatten_state(state: TrainState, layout: flat.Layout) -> TrainState:
    """The flat form -> tree-form state (what checkpoints hold and `run` returns)."""
    opt = state.opt
    return state._replace(
        params=layout.unravel(state.params),
        opt=opt._replace(mu=layout.unravel(opt.mu), nu=layout.unravel(opt.nu), ema=layout.unravel(opt.ema)),
    )


def _cast(tree, dtype):
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def make_train_step(
    loss_fn: Callable,
    optim_cfg: optim.OptimConfig,
    compute_dtype: str = "float32",
    mesh=None,
    *,
    total_steps: int,
    layout: flat.Layout | None = None,
):
    """-> jitted `train_step(state, batch, schedule_steps=None) -> (state, metrics)` sharded over `mesh`
    (default: all devices); the learning-rate schedule's length is `schedule_steps` (a traced int32
    scalar: changing it does not recompile) or, when None, `total_steps` (the run's loop.steps).
    With `layout` (fpjax.flat, of the params), the state is in `flatten_state`'s flat form."""
    mesh = mesh or data_mesh()
    dtype = jnp.dtype(compute_dtype)
    replicated = NamedSharding(mesh, P())
    guarded = dataclasses.replace(optim_cfg, skip_nonfinite=True)  # the loop always guards
    names: list[str] = []  # the gradient's leaves, in the order of metrics["nonfinite_grad_leaf"]

    def step_fn(state: TrainState, batch, schedule_steps=None):
        length = total_steps if schedule_steps is None else schedule_steps
        key = jax.random.fold_in(jax.random.wrap_key_data(state.key), state.step)

        def objective(params):
            loss, aux = loss_fn(_cast(params, dtype), batch, key)
            return loss.astype(jnp.float32), aux

        params = state.params if layout is None else layout.unravel(state.params)
        (loss, aux), grads = jax.value_and_grad(objective, has_aux=True)(params)
        grads = tree_grads = _cast(grads, jnp.float32)
        paths = jax.tree_util.tree_flatten_with_path(tree_grads)[0]
        names[:] = [jax.tree_util.keystr(path) for path, _ in paths]  # at trace time
        decay = None
        if layout is not None:
            grads, decay = layout.ravel(grads, jnp.float32), layout.decay_masks()
        # One guard (loss and gradient norm finite), applied element-wise inside the update rather
        # than as a second selection over every state array.
        new_params, new_opt, opt_metrics = optim.update(
            grads, state.opt, state.params, guarded, length, ok=jnp.isfinite(loss), decay=decay
        )
        finite = ~opt_metrics["skipped"]
        # Which gradient went bad, for the record of a skipped step; computed only then.
        bad_leaf = jax.lax.cond(finite, lambda: jnp.int32(-1), lambda: _first_nonfinite(tree_grads))
        state = TrainState(
            step=state.step + 1,
            params=new_params,
            opt=new_opt,
            key=state.key,
            nonfinite_streak=jnp.where(finite, 0, state.nonfinite_streak + 1),
            skipped=state.skipped + (~finite).astype(jnp.int32),
        )
        metrics = {"loss": loss, **aux, **opt_metrics, "finite": finite, "nonfinite_grad_leaf": bad_leaf}
        return state, metrics

    return _NamedStep(jax.jit(step_fn, out_shardings=(replicated, replicated), donate_argnums=(0,)), names)


class _NamedStep:
    """The jitted step, with the names of its gradient's leaves (known once it is traced) for the
    record of a skipped step."""

    def __init__(self, fn, names: list[str]):
        self.fn, self.grad_leaf_names = fn, names

    def __call__(self, *args, **kwargs):
        return self.fn(*args, **kwargs)

    def __getattr__(self, name):  # lower(), trace(), ... of the jitted function
        return getattr(self.fn, name)


def _first_nonfinite(tree) -> jax.Array:
    """Index of the first leaf holding a NaN or inf (int32; -1: none, the loss alone was not finite)."""
    flags = jnp.stack([~jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(tree)])
    return jnp.where(jnp.any(flags), jnp.argmax(flags), -1).astype(jnp.int32)


def shard_batch(batch, mesh=None):
    """Host batch (this process's rows) -> global arrays sharded on the leading axis."""
    mesh = mesh or data_mesh()
    sharding = NamedSharding(mesh, P(DATA_AXIS))
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), batch)


def replicate(tree, mesh=None):
    mesh = mesh or data_mesh()
    # Copy each leaf: the train step donates its state, and aliased leaves (the EMA starts as the
    # parameters) would be donated twice.
    tree = jax.tree.map(lambda x: np.array(x, copy=True), tree)
    return jax.device_put(tree, NamedSharding(mesh, P()))


class _Progress:
    """The console's progress line. The first step's time (from here to its end: compilation and
    the first batch) is reported once, apart; the rate counts only the steps after it."""

    def __init__(self, total: int, start: int, desc: str, clock=time.perf_counter, stream=None):
        self.total, self.start, self.desc, self.clock = total, start, desc, clock
        self.stream = stream or sys.stderr
        self.t0 = clock()
        self.first = None  # (clock, step) when the first step was done
        self.compile_s = None

    def compiled(self, ready=None) -> None:
        """After the first step: waits for `ready` (the step's output) so the time is the device's."""
        if ready is not None:
            jax.block_until_ready(ready)
        now = self.clock()
        self.first, self.compile_s = (now, self.start + 1), now - self.t0
        print(f"{self.desc}: compiled in {self.compile_s:.1f} s (first step)", file=self.stream, flush=True)

    def update(self, step: int, metrics: dict, samples_per_step: int) -> None:
        frac = step / max(self.total, 1)
        bar = "#" * int(24 * frac) + "." * (24 - int(24 * frac))
        shown = " ".join(f"{k}={v:.4g}" for k, v in metrics.items() if isinstance(v, float) and k != "wall_s")
        t_first, s_first = self.first or (self.t0, self.start)
        if step > s_first:
            rate = (step - s_first) / max(self.clock() - t_first, 1e-9)
            speed = f"{rate:.2f} it/s {rate * samples_per_step:.1f} samples/s"
        else:  # only the first step so far: no rate past compilation yet
            speed = f"compiled in {self.compile_s or 0.0:.1f} s"
        cli.progress_print(f"{self.desc} [{bar}] {step}/{self.total} {speed} {shown}", self.stream)

    def close(self):
        cli.progress_close(self.stream)


def _to_host(metrics: dict) -> dict:
    out = {}
    for k, v in jax.device_get(metrics).items():
        v = np.asarray(v)
        out[k] = bool(v) if v.dtype == bool else float(v)
    return out


def _past(deadline: float) -> bool:
    """Whether the wall-time budget is spent; across processes, process 0's clock decides for all, so
    every process stops after the same step (a process that stopped alone would hang the others)."""
    late = time.perf_counter() > deadline
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        late = bool(multihost_utils.broadcast_one_to_all(np.asarray(late)))
    return late


def fitted_schedule(first: tuple[float, int] | None, done: int, deadline: float, steps: int, now=None) -> int:
    """The step a time cap will stop the run at: `done` plus the steps per second measured since
    `first` (clock, step after compilation) times the seconds left, within [done + 1, steps]. Across
    processes process 0's figure is used by all (the schedule is an input of the one sharded step)."""
    now = time.perf_counter() if now is None else now
    end = steps  # no rate past compilation yet
    if first is not None and done > first[1] and now > first[0]:
        rate = (done - first[1]) / (now - first[0])
        end = int(np.clip(round(done + rate * max(deadline - now, 0.0)), done + 1, steps))
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        end = int(multihost_utils.broadcast_one_to_all(np.asarray(end, np.int32)))
    return end


METRICS_FILE = "metrics.jsonl"  # one JSON row per log step (and per skipped step), in run_dir


def metrics_rows(run_dir: str) -> list[dict]:
    """The rows of a run's metrics log, oldest first; [] if it has none."""
    try:
        with open(os.path.join(run_dir, METRICS_FILE)) as f:
            return [json.loads(line) for line in f if line.strip()]
    except FileNotFoundError:
        return []


def _truncate_log(path: str, step: int) -> None:
    """Drop log lines past the checkpoint we resume from (a crashed run logged steps it then lost)."""
    if not os.path.exists(path):
        return
    with open(path) as f:
        lines = [line for line in f if line.strip()]
    keep = [line for line in lines if json.loads(line).get("step", 0) <= step]
    if len(keep) == len(lines):
        return
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.writelines(keep)
    os.replace(tmp, path)


def _nl() -> str:
    """A newline ending a terminal's in-place progress bar first; nothing in a log file."""
    return "\n" if sys.stderr.isatty() else ""


def _bad_leaf(host: dict, names: list[str]) -> None:
    """metrics' nonfinite_grad_leaf (an index) -> the leaf's name, on a skipped step's record only."""
    i = int(host.pop("nonfinite_grad_leaf", -1))
    if not host["finite"]:
        host["nonfinite_grad"] = names[i] if 0 <= i < len(names) else "none (the loss alone)"


def _log_skipped(log, pending, desc: str, names: list[str]) -> None:
    """Writes the metrics of every non-finite step among `pending` (step, device metrics), so the first
    NaN's step, loss, gradient norm and first non-finite gradient leaf are on record even between log
    lines; each also gets a stderr line."""
    for done, m in pending:
        host = _to_host(m)
        if host["finite"]:
            continue
        _bad_leaf(host, names)
        host["step"] = done
        log.write(json.dumps(host) + "\n")
        print(f"{_nl()}{desc}: step {done} skipped: loss {host['loss']}, gradient norm {host['grad_norm']}, "
              f"first non-finite gradient {host['nonfinite_grad']}", file=sys.stderr)  # fmt: skip


# Config fields (dotted paths in the callers' configs: train.vae, train.distill, train.wam) that a
# resume may change. Anything else (batch size, seed, data, model, optimizer) changes the data order,
# the model or the optimizer state the checkpoint was made with, so a resume under it is refused.
RESUME_MAY_CHANGE = frozenset(
    {
        "run_dir",  # the checkpoints are the run, not the path they were found under
        "loop.steps",  # extending (or shortening) a run moves the schedule's end with it
        "optim.total_steps",  # gone (it is loop.steps now); old runs' config.json still carry it
        "loop.max_minutes", "loop.fit_schedule", "loop.resume", "loop.overwrite",  # how this invocation runs
        "loop.log_every", "loop.ckpt_every", "loop.keep_ckpts", "loop.max_nonfinite",  # bookkeeping
        "eval_batches", "sample_steps", "sample_shift",  # evaluation after training, not the training itself
        "loop.flat_state",  # the same update in another memory layout (float rounding of the norm's sum)
        "data.cache_dir", "cache_latents",  # where latents are cached, and whether: the same numbers
    }
)  # fmt: skip


def _check_resume_config(saved: dict, current: dict, run_dir: str, flag_prefix: str, desc: str) -> None:
    """Refuse a resume whose config differs from the checkpoint's outside RESUME_MAY_CHANGE, naming
    each field; fields only one side has (added or dropped by a code change) are only reported."""
    changes = checkpoint.config_changes(saved, current, RESUME_MAY_CHANGE)
    changed = [c for c in changes if checkpoint.ABSENT not in c[1:]]
    if changed:
        shown = ", ".join(f"{k}: {old!r} -> {new!r}" for k, old, new in changed)
        raise ValueError(
            f"{desc}: refusing to resume {run_dir}: the config differs from its checkpoint's in {shown}. "
            f"Resume with the saved values, or start over in another run_dir "
            f"(or with --{flag_prefix}overwrite=true)"
        )
    if changes:
        shown = ", ".join(f"{k} ({'new' if old == checkpoint.ABSENT else 'gone'})" for k, old, _ in changes)
        print(f"{desc}: config fields not in both the checkpoint and this run: {shown}", file=sys.stderr)


def run(
    run_dir: str,
    loop_cfg: LoopConfig,
    optim_cfg: optim.OptimConfig,
    loss_fn: Callable,
    init_params: Callable[[], Any],
    batch_at: Callable[[int], dict],
    config_json: dict,
    desc: str = "train",
    flag_prefix: str = "loop.",
) -> TrainState:
    """Train to `loop_cfg.steps`, resuming from the latest checkpoint in `run_dir` when asked.

    `batch_at(step)` returns this process's rows of the batch for that step (deterministic in step).
    Metrics go to `run_dir/metrics.jsonl` (appended across resumes) and the console. The run holds
    `run_dir`'s lock throughout (checkpoint.RunLock): a second run on it is refused. A resume whose
    config changed outside RESUME_MAY_CHANGE is refused. `flag_prefix` is the command-line section
    of `loop_cfg` (`wam.loop.` in train.phase2), for messages that name a flag.
    """
    validate(loop_cfg, desc, optim_cfg)
    # Process 0 alone (it writes the checkpoints): the processes of one multi-host run may share the
    # directory, and each taking the lock would refuse its peers.
    with checkpoint.RunLock(run_dir) if jax.process_index() == 0 else contextlib.nullcontext():
        return _train(run_dir, loop_cfg, optim_cfg, loss_fn, init_params, batch_at, config_json, desc,
                      flag_prefix)  # fmt: skip


def _train(run_dir, loop_cfg, optim_cfg, loss_fn, init_params, batch_at, config_json, desc, flag_prefix):
    """`run`'s body, under the run directory's lock."""
    checkpoint.prepare_run_dir(
        run_dir, resume=loop_cfg.resume, overwrite=loop_cfg.overwrite, flag_prefix=flag_prefix
    )
    mesh = data_mesh()
    state = init_state(init_params(), optim_cfg, loop_cfg.seed)

    def check(meta):  # before the arrays: a changed model would otherwise show as an array mismatch
        _check_resume_config(meta.config, config_json, run_dir, flag_prefix, desc)

    restored = checkpoint.restore_latest(run_dir, state, check=check)
    if restored is not None:
        state, meta = restored
        print(f"{desc}: resumed from step {meta.step} in {run_dir}", file=sys.stderr)
    layout = flat.Layout.of(state.params) if uses_flat_state(loop_cfg.flat_state) else None
    if layout is not None:
        state = flatten_state(state, layout)
    state = replicate(state, mesh)
    step_fn = make_train_step(loss_fn, optim_cfg, loop_cfg.compute_dtype, mesh, total_steps=loop_cfg.steps,
                              layout=layout)  # fmt: skip

    def as_tree(state):  # the host copy of the state in tree form, for checkpoints and the caller
        host = jax.device_get(state)
        return host if layout is None else unflatten_state(host, layout)

    start = int(state.step)
    progress = _Progress(loop_cfg.steps, start, desc)
    log_path = os.path.join(run_dir, METRICS_FILE)
    writer = jax.process_index() == 0  # one metrics log per run, as one checkpoint writer
    if writer:
        _truncate_log(log_path, start)
    t_start = time.perf_counter()
    deadline = t_start + 60 * loop_cfg.max_minutes if loop_cfg.max_minutes > 0 else None
    schedule = np.int32(loop_cfg.steps)  # the LR schedule's length, refitted to the cap at log steps
    pending, skipped_seen = [], int(state.skipped)  # metrics since the last log line, still on the device
    with open(log_path, "a") if writer else open(os.devnull, "w") as log:
        for step in range(start, loop_cfg.steps):
            state, metrics = step_fn(state, shard_batch(batch_at(step), mesh), schedule)
            if step == start:
                progress.compiled(state.step)  # one wait, so the rate leaves compilation out
            done = step + 1
            pending.append((done, metrics))
            at_log = done % loop_cfg.log_every == 0
            out_of_time = deadline is not None and at_log and _past(deadline)
            last = done == loop_cfg.steps or out_of_time
            # Host reads (metrics, the non-finite streak) only at log steps: a read every step would
            # sync the device each step and stall the host's batch preparation behind it.
            if at_log or last:
                skipped_now = int(state.skipped)
                if skipped_now > skipped_seen:  # a step between log lines was skipped: put it on record
                    _log_skipped(log, pending[:-1], desc, step_fn.grad_leaf_names)
                pending, skipped_seen = [], skipped_now
                host = _to_host(metrics)
                _bad_leaf(host, step_fn.grad_leaf_names)
                host["step"] = done
                host["skipped_total"] = skipped_now
                host["wall_s"] = round(time.perf_counter() - t_start, 3)  # since this invocation's start
                host["schedule_steps"] = int(schedule)
                log.write(json.dumps(host) + "\n")
                log.flush()
                progress.update(done, host, loop_cfg.batch_size)
                if int(state.nonfinite_streak) >= loop_cfg.max_nonfinite:
                    progress.close()
                    raise FloatingPointError(
                        f"{desc}: {int(state.nonfinite_streak)} non-finite steps in a row at step {done} "
                        f"(loss or gradient NaN/inf); lower the learning rate or check the data. "
                        f"The last good checkpoint is in {run_dir}."
                    )
            if (done % loop_cfg.ckpt_every == 0 or last) and jax.process_index() == 0:
                checkpoint.save(run_dir, done, as_tree(state), config=config_json, keep=loop_cfg.keep_ckpts)
            if at_log and deadline is not None and loop_cfg.fit_schedule and not last:
                schedule = np.int32(fitted_schedule(progress.first, done, deadline, loop_cfg.steps))
            if out_of_time:
                print(
                    f"{_nl()}{desc}: max_minutes={loop_cfg.max_minutes} reached at step"
                    f" {done}/{loop_cfg.steps};"
                    f" checkpoint saved, --{flag_prefix}resume=true continues",
                    file=sys.stderr,
                )
                break
    progress.close()
    return state if layout is None else replicate(as_tree(state), mesh)
