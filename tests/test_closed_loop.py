"""envs.closed_loop.run stops early once every episode has ended, with the result of the full scan."""

import jax
import jax.numpy as jnp
import numpy as np

from envs import closed_loop, forest, quadrotor
from envs import env as envlib
from fpjax import bernstein as bz


def _straight(state, key):
    """Fly straight ahead at the commanded speed (ego frame), blind: episodes end at different times
    (a trunk in the way, or the goal)."""
    o = state.obs
    p0 = jnp.zeros((o.speed_cmd.shape[0], 3))
    ahead = jnp.linspace(3 / 7, 1.0, 5)[None, :, None] * jnp.array([1.0, 0.0, 0.0])
    free = ahead * o.speed_cmd[:, None, None]
    v0 = o.state_goal_25[:, 3:6]
    return bz.full_points(p0, v0, 0 * v0, free * bz.HORIZON_S)


def _scan_reference(planner, state, key, max_steps):
    """The plain fixed-length loop the early-stopping one must equal."""

    def body(carry, k):
        memory, st = carry
        memory, ctrl = planner.plan(memory, st, k)
        new = jax.vmap(envlib.step)(st, ctrl)
        qs = jax.vmap(quadrotor.read_state)(new.data)
        return (memory, new), {"pos": qs.pos_x3, "vel": qs.vel_x3, "done": new.status.done, "ctrl_ego": ctrl}

    (_, final), trace = jax.lax.scan(body, (planner.init(state), state), jax.random.split(key, max_steps))
    return final, trace


def test_early_stop_equals_the_full_scan():
    cfg = envlib.EnvConfig(world=forest.WorldConfig(sparsity=10.0, route_length=8.0), max_time=3.0)
    speeds = jnp.array([3.0, 6.0, 8.0])
    state = closed_loop.reset_episodes(jax.random.split(jax.random.key(3), 3), speeds, cfg)
    planner = closed_loop.stateless(_straight)
    max_steps, key = 40, jax.random.key(1)
    final, trace = jax.jit(lambda s, k: closed_loop.run(planner, s, k, max_steps, record=True))(state, key)
    ref_final, ref_trace = jax.jit(lambda s, k: _scan_reference(planner, s, k, max_steps))(state, key)
    done = np.asarray(ref_trace["done"])
    assert done[-1].all()  # every episode ended in the window ...
    assert len(set(np.argmax(done, axis=0).tolist())) > 1  # ... at different steps
    first_all = int(np.argmax(done.all(axis=1)))
    assert first_all < max_steps - 5  # so the loop had steps left to skip
    for a, b in zip(jax.tree.leaves(final), jax.tree.leaves(ref_final), strict=True):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for k in ("pos", "vel", "done"):
        np.testing.assert_array_equal(np.asarray(trace[k]), np.asarray(ref_trace[k]))
    # Rows up to the stop are the planner's real outputs too.
    np.testing.assert_array_equal(
        np.asarray(trace["ctrl_ego"][: first_all + 1]), np.asarray(ref_trace["ctrl_ego"][: first_all + 1])
    )
    assert closed_loop.summarize(final, speeds)["episodes"] == 3


def test_a_planner_that_emits_nan_is_counted_as_diverged_not_timeout():
    cfg = envlib.EnvConfig(world=forest.WorldConfig(sparsity=15.0, route_length=8.0), max_time=1.0)
    speeds = jnp.array([3.0, 3.0, 3.0])
    state = closed_loop.reset_episodes(jax.random.split(jax.random.key(4), 3), speeds, cfg)

    def half_nan(state, key):  # episode 0 gets a NaN reference; the others hover in place
        hover = jnp.zeros((3, 8, 3))
        return hover.at[0].set(jnp.nan)

    final, _ = jax.jit(lambda s, k: closed_loop.run(closed_loop.stateless(half_nan), s, k, 10))(
        state, jax.random.key(0)
    )
    ep = closed_loop.episode_metrics(final, speeds)
    assert ep["diverged"].tolist() == [True, False, False]
    assert ep["timeout"].tolist() == [False, True, True]  # 1 s is too short to fly 8 m
    pooled = closed_loop.pool(ep)
    assert pooled["diverged_rate"] == 1 / 3 and pooled["timeout_rate"] == 2 / 3
