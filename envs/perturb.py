"""Recovery data: the expert's executed plan pushed off course in bursts (DART-style noise injection).

Behaviour cloning on the expert's own flights sees almost no states off the expert's path: it holds
its altitude and its line, so a student's small errors lead where no label was ever given (the
CPU-scale FlowPilot sank steadily into the ground that way; its plans' z points drifted by 0.1-0.3 m
per replan and nothing in the data showed a climb back). Here, in a `fraction` of the world slots,
every `period_steps` replans a burst of `burst_steps` replans executes the expert's plan with its free
points shifted by an offset drawn once per burst: ego frame, zero forward, ramped from nothing at b3
to the full offset at b7, so p0, v0 and a0 stay continuous and the controller tracks a smooth plan.

The label of every sample stays the expert's clean plan at the visited state. envs.generate keeps a
sample only when no step of its window [i, i + window] was perturbed, so its future frames are an
unperturbed expert flight from that state, as in the clean data, and the first samples after a burst
are the expert recovering from where the burst left it.

Shapes: B world slots; ``ctrl_Bx8x3`` plans of eight control points.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fpjax import bernstein as bz


@dataclasses.dataclass(frozen=True)
class PerturbConfig:
    fraction: float = 0.0  # share of world slots that fly bursts; 0: off (plain expert data)
    period_steps: int = 40  # replans from one burst's start to the next (4 s)
    burst_steps: int = 8  # replans of each burst (0.8 s)
    sigma_lateral_m: float = 1.5  # std of the offset's left/right component at b7
    sigma_z_m: float = 1.0  # std of its vertical component at b7

    def __post_init__(self):
        if not 0.0 <= self.fraction <= 1.0:
            raise ValueError(f"PerturbConfig.fraction={self.fraction!r} must be in [0, 1]")
        if not 1 <= self.burst_steps < self.period_steps:
            raise ValueError(
                f"PerturbConfig.burst_steps={self.burst_steps!r} must be in [1, period_steps="
                f"{self.period_steps!r})"
            )
        for name in ("sigma_lateral_m", "sigma_z_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"PerturbConfig.{name}={getattr(self, name)!r} must be >= 0")

    @property
    def on(self) -> bool:
        return self.fraction > 0.0


class Schedule(NamedTuple):
    """Which slots fly bursts, and where in its period each slot starts (bursts are out of phase)."""

    perturbed_B: jnp.ndarray  # bool
    phase_B: jnp.ndarray  # int32 in [0, period_steps)
    key: jnp.ndarray  # the offsets' key: burst c of slot b draws from fold_in(fold_in(key, b), c)


def schedule(key, n_worlds: int, cfg: PerturbConfig) -> Schedule:
    """A segment's burst schedule over its world slots (a deterministic function of key)."""
    k_pick, k_phase, k_offset = jax.random.split(key, 3)
    perturbed = jax.random.uniform(k_pick, (n_worlds,)) < cfg.fraction
    phase = jax.random.randint(k_phase, (n_worlds,), 0, cfg.period_steps, jnp.int32)
    return Schedule(perturbed, phase, k_offset)


def active_B(sched: Schedule, step, cfg: PerturbConfig) -> jnp.ndarray:
    """Bool per slot: is replan `step` (of the segment) inside one of the slot's bursts?"""
    return sched.perturbed_B & ((step + sched.phase_B) % cfg.period_steps < cfg.burst_steps)


def offsets_Bx3(sched: Schedule, step, cfg: PerturbConfig) -> jnp.ndarray:
    """Each slot's ego-frame offset of the burst that `step` falls in (constant over a burst)."""
    cycle = (step + sched.phase_B) // cfg.period_steps
    sigma = jnp.array([0.0, cfg.sigma_lateral_m, cfg.sigma_z_m], jnp.float32)

    def one(b, c):
        return jax.random.normal(jax.random.fold_in(jax.random.fold_in(sched.key, b), c), (3,)) * sigma

    return jax.vmap(one)(jnp.arange(sched.phase_B.shape[0]), cycle)


# Weight of the offset on each control point: the fixed ones keep p0, v0, a0; b7 takes all of it.
RAMP_8 = np.array([0.0] * bz.NUM_FIXED + [(i + 1) / bz.NUM_FREE for i in range(bz.NUM_FREE)], np.float32)


def apply(ctrl_Bx8x3, offset_Bx3, active):
    """The executed plans: the offset ramped onto the free points where `active`, else unchanged."""
    shifted = ctrl_Bx8x3 + RAMP_8[None, :, None] * offset_Bx3[:, None, :]
    return jnp.where(active[:, None, None], shifted, ctrl_Bx8x3)


def clean_windows(perturbed_SxB: np.ndarray, rows_R: np.ndarray, window: int) -> np.ndarray:
    """(R, B) bool: no step of rows r..r+window was perturbed, per slot (host-side, numpy)."""
    csum = np.concatenate([np.zeros((1, perturbed_SxB.shape[1]), np.int64), np.cumsum(perturbed_SxB, 0)])
    return (csum[rows_R + window + 1] - csum[rows_R]) == 0
