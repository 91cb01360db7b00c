"""On-policy data aggregation (DAgger-style) in the batched simulator: mixed rollouts and their labels.

Behaviour cloning on expert flights never shows a policy the states its own errors lead to. Here a
policy flies, mixed with the privileged expert: at every replan each world executes the expert's plan
with probability `beta` and the policy's otherwise (a fresh coin per world and replan). Every
`sample_every` replans the visited state is recorded with the expert's plan from that state as its
label, and the label's 8 future depth frames come from a branch of the simulation that flies the
labelled plan open loop (`envs.env.plan_future`): the future depth of the label, never of the path the
mixture went on to fly. A sample is kept only where the expert found a collision-free plan.

Everything runs in one jitted program per chunk: the policy's network, the expert, the branches and
the physics (`make_chunk_fn`); its weights come in as arguments (`closed_loop.Planner.consts`).
The policy's memory (none for the learned planner) is carried across auto-resets unchanged, so
`policy` should be stateless.

Shapes: B worlds, M sampled replans in a chunk, F future frames, H x W depth.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import closed_loop
from envs import env as envlib
from envs import expert as expertlib
from fpjax import bernstein as bz

FUTURE = 8  # future frames per sample (DESIGN.md), 0.2 s apart


def _tally(state, use_exp) -> dict:
    """What one replan of the mixture adds to a record's counts, per world."""
    done = state.status.done  # an episode ended at this replan
    return {"episodes_ended": done, "successes": done & state.status.success,
            "collisions": done & state.status.collision, "expert_replans": use_exp}  # fmt: skip


def _label(state, ctrl_exp, info, frame_stride: int) -> dict:
    """The record of a labelled state: its observation, the expert's plan and that plan's future."""
    future = jax.vmap(lambda s, c: envlib.plan_future(s, c, FUTURE, frame_stride)[0])(state, ctrl_exp)
    obs = state.obs
    return {
        "depth": jnp.concatenate([obs.depth_HxW[:, None], future], axis=1),
        "state_goal": obs.state_goal_25,
        "speed_cmd": obs.speed_cmd,
        "prev_ctrl": obs.prev_ctrl_8x3,
        "prev_valid": obs.prev_valid,
        "label_free": ctrl_exp[:, bz.NUM_FIXED :],
        "episode": state.episode,
        "keep": info["feasible"],
    }


def sample_step(policy: closed_loop.Planner, ecfg: expertlib.ExpertConfig, beta, sample_every: int,
                frame_stride: int):  # fmt: skip
    """(memory, state), key -> (memory, state), record: one labelled sample per world, then
    `sample_every` replans of the mixture (the first at the sampled state).

    Key k splits into (label, first, rest): the sampled state's expert plan (the label, which its first
    replan executes where the coin says so) draws on `label`; replan j's policy and coin on the 2nd and
    3rd of split(first, 3) for j = 0, else of split(split(rest, sample_every - 1)[j - 1], 3), whose
    1st is that replan's expert key."""

    def replan(carry, xs):
        memory, state, rec, tally = carry
        j, k_exp, k_pol, k_mix = xs
        ctrl_exp, info = closed_loop.expert_plan_batch(state, k_exp, ecfg)
        # The label is taken at the first replan only: one copy of the expert, the policy's sampler and
        # the physics in the program (its compile time), the branch's future frames only where taken.
        rec = jax.lax.cond(j == 0, lambda: _label(state, ctrl_exp, info, frame_stride), lambda: rec)
        memory, ctrl_pol = policy.plan(memory, state, k_pol)
        use_exp = jax.random.uniform(k_mix, state.speed_cmd.shape) < beta
        ctrl = jnp.where(use_exp[:, None, None], ctrl_exp, ctrl_pol)
        state = envlib.step_batch(state, ctrl)
        tally = jax.tree.map(lambda a, t: a + t.astype(jnp.int32), tally, _tally(state, use_exp))
        return (memory, state, rec, tally), None

    def body(carry, key):
        memory, state = carry
        k_label, k_first, k_rest = jax.random.split(key, 3)
        k_Sx3 = jax.vmap(lambda k: jax.random.split(k, 3))(
            jnp.concatenate([k_first[None], jax.random.split(k_rest, sample_every - 1)])
        )
        k_exp = jnp.concatenate([k_label[None], k_Sx3[1:, 0]])
        shapes = jax.eval_shape(
            lambda s, k: _label(s, *closed_loop.expert_plan_batch(s, k, ecfg), frame_stride), state, k_label
        )
        rec = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
        zeros = jnp.zeros(state.speed_cmd.shape, jnp.int32)
        tally = dict.fromkeys(("episodes_ended", "successes", "collisions", "expert_replans"), zeros)
        xs = (jnp.arange(sample_every), k_exp, k_Sx3[:, 1], k_Sx3[:, 2])
        (memory, state, rec, tally), _ = jax.lax.scan(replan, (memory, state, rec, tally), xs)
        return (memory, state), {**rec, **tally}

    return body


def make_chunk_fn(policy: closed_loop.Planner, ecfg: expertlib.ExpertConfig, sample_every: int,
                  frame_stride: int, n_samples: int):  # fmt: skip
    """jit(consts, memory, state, key, beta) -> ((memory, state), records with leading dim n_samples);
    beta is traced, so one compiled chunk serves every round's mixture."""

    def chunk(consts, memory, state, key, beta):
        body = sample_step(closed_loop.bind(policy, consts), ecfg, beta, sample_every, frame_stride)
        return jax.lax.scan(body, (memory, state), jax.random.split(key, n_samples))

    return jax.jit(chunk)
