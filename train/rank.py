"""FlowPilot's samples ranked on the current depth image: draw K plans, fly the one the image clears.

A flow-matching policy is a distribution over plans; one Euler-sampled draw per replan flies whatever
that draw is, a trunk-grazing outlier included. The same replan can instead draw K plans from K noise
seeds (one batched call of the sampler, the conditioning latent encoded once) and keep the one with
the lowest onboard cost. The cost is the YOPO-style planner's (envs.baselines.yopo.score): collision
of the drone's sphere against the observed surfaces of this one depth image (hard and soft margins),
flying into space the camera does not see, progress, speed, dynamic limits, smoothness, altitude and
consistency with the previous plan. It reads only the observation (depth, state-goal vector, commanded
speed, previous plan), never the world, so the ranked planner flies from onboard sensing like the rest.

`rank(ctrl_BxKx8x3, obs, cam, cfg)` -> (ctrl_Bx8x3, best_B, cost_BxK). Shapes: B worlds, K samples per
world, H x W depth image.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import camera
from envs.baselines import yopo

RANK_SAMPLES = 8  # train.evaluate's flowpilot_ranked: plans drawn per replan
COST = yopo.YopoConfig()  # the ranking cost: the YOPO-style planner's own weights


def costs(ctrl_BxKx8x3, depth_BxHxW, state_goal_Bx25, speed_B, prev_Bx8x3, prev_valid_B,
          cam: camera.CameraConfig, cfg: yopo.YopoConfig = COST):  # fmt: skip
    """The YOPO-style onboard cost of every sample, (B, K); lower is better."""
    speed_B = jnp.maximum(jnp.asarray(speed_B, jnp.float32), 0.5)  # as yopo.plan_one's floor

    def one(ctrl_Kx8x3, depth_HxW, s_25, speed, prev_8x3, valid):
        return yopo.score(ctrl_Kx8x3, depth_HxW, s_25, speed, prev_8x3, valid, cfg, cam)

    return jax.vmap(one)(ctrl_BxKx8x3, depth_BxHxW, state_goal_Bx25, speed_B, prev_Bx8x3, prev_valid_B)


def rank(ctrl_BxKx8x3, obs, cam: camera.CameraConfig, cfg: yopo.YopoConfig = COST):
    """The lowest-cost sample of each world -> (ctrl_Bx8x3, best_B, cost_BxK); `obs` an envs.env
    observation (depth_HxW, state_goal_25, speed_cmd, prev_ctrl_8x3, prev_valid, batched)."""
    cost_BxK = costs(ctrl_BxKx8x3, obs.depth_HxW, obs.state_goal_25, obs.speed_cmd, obs.prev_ctrl_8x3,
                     obs.prev_valid, cam, cfg)  # fmt: skip
    best_B = jnp.argmin(cost_BxK, axis=-1)
    ctrl_Bx8x3 = jnp.take_along_axis(ctrl_BxKx8x3, best_B[:, None, None, None], axis=1)[:, 0]
    return ctrl_Bx8x3, best_B, cost_BxK
