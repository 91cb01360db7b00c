"""The onboard planner loop, as a class a ROS 2 node calls (no ROS, no JAX in here).

Per depth frame (the node's image callback) ``OnboardPlanner.plan`` does:

 1. preprocessing: a raw D455 frame, 848x480 16UC1 in mm (or 32FC1 in m), to the 160x96 metres
    image of DESIGN.md with fpjax.base.depth_preprocess.preprocess_depth, the very function that
    prepared the real training bags, so onboard and training depth cannot drift apart;
 2. state into the ego frame: world-frame odometry p, v, q and the goal -> the 25-d
    state-goal vector. a0 and j0 default to the executing plan's at the current plan time, as the
    simulator's observations define them (envs/env.py), so consecutive plans join with continuous
    acceleration;
 3. previous-trajectory bookkeeping: the last plan's control points, kept in the world frame,
    moved rigidly into the current ego frame (as the data pipelines build T_p); none, or one older
    than ``max_prev_age_s``, gives prev_valid = False and the model's null embedding;
 4. inference through a backend (``TorchBackend``, ``OrtBackend``, or export.tensorrt's runner), with
    fresh standard-normal noise per plan;
 5. b0..b2 from (p0, v0, a0) and the five predicted points -> 8 control points, stored in the world frame.

``reference(t)`` then samples the newest plan for a 100 Hz controller: position, velocity,
acceleration, jerk, yaw along the velocity and yaw rate (envs.controller.bernstein_ref), clamped to
the horizon. Bad input raises ``PlannerInputError`` naming the field: wrong image shape or dtype,
non-finite or zero-norm state, negative speed. Input the planner can fly with but should not be
trusted is flagged in ``Plan.warnings``: a commanded speed outside the trained range (clamped into
it) and a frame with (almost) no valid depth.

The host math is numpy, float64, from the JAX-free bottom layer: the Bernstein curve (fpjax.base.curve)
and the yaw-only ego frame and state-goal vector (fpjax.base.geometry; quaternions (w, x, y, z)).

Shape legend: ``...`` leading dims, ``x3`` vector, ``x4`` quaternion, ``8x3`` control points, N times.
"""

from __future__ import annotations

import dataclasses
import json
import time
from typing import NamedTuple

import numpy as np

from export import spec
from fpjax.base import model_spec as ms
from fpjax.base.curve import derivative, full_points
from fpjax.base.geometry import ego_to_world_points, state_goal, world_to_ego_points, yaw_of_quat


class FlatRef(NamedTuple):
    """The controller's flat output at one instant (envs.controller.bernstein_ref), world frame."""

    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    jerk: np.ndarray
    yaw: float
    yaw_rate: float


def flat_reference(ctrl_8x3, t: float, yaw_hold: float, T: float = ms.HORIZON_S, yaw_speed_min=0.5):
    """p, v, a, j at plan time t; yaw along the horizontal velocity, held below ``yaw_speed_min``."""
    p, v, a, j = (derivative(ctrl_8x3, [t], r, T)[..., 0, :] for r in range(4))
    s2 = v[0] ** 2 + v[1] ** 2
    if s2 > yaw_speed_min**2:
        return FlatRef(p, v, a, j, float(np.arctan2(v[1], v[0])), float((v[0] * a[1] - v[1] * a[0]) / s2))
    return FlatRef(p, v, a, j, float(yaw_hold), 0.0)


# ------------------------------------------------------------------ planner loop
DEPTH_ENCODINGS = {np.dtype(np.uint16): "16UC1", np.dtype(np.float32): "32FC1"}


class PlannerInputError(ValueError):
    """The node passed something the planner cannot use; the message names it."""


class TorchBackend:
    """An export.torch_model.Planner (optionally on CUDA) behind the backend call."""

    def __init__(self, planner, device: str = "cpu"):
        import torch

        self.torch, self.device = torch, torch.device(device)
        self.planner = planner.to(self.device).eval()
        self.model_cfg = planner.model_cfg

    def __call__(self, inputs: dict) -> np.ndarray:
        t = self.torch
        with t.inference_mode():
            out = self.planner(**{k: t.from_numpy(v).to(self.device) for k, v in inputs.items()})
        return (out[0] if isinstance(out, tuple) else out).float().cpu().numpy()


class OrtBackend:
    """An onnxruntime session of export.onnx's graph; the model config comes from its metadata."""

    def __init__(self, path: str, providers=None):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.log_severity_level = 3  # errors only: constant-folding warnings mean nothing onboard
        self.session = ort.InferenceSession(path, opts, providers=providers or ["CPUExecutionProvider"])
        meta = json.loads(self.session.get_modelmeta().custom_metadata_map["flowpilot_config"])
        self.model_cfg = spec.from_dict(ms.ModelConfig, meta["model_config"], f"{path} metadata")
        self.names = [i.name for i in self.session.get_inputs()]

    def __call__(self, inputs: dict) -> np.ndarray:
        return self.session.run(["free"], {k: inputs[k] for k in self.names})[0]


@dataclasses.dataclass(frozen=True)
class RuntimeConfig:
    raw_hw: tuple[int, int] = (480, 848)  # D455 depth stream, rows x columns
    depth_scale_m: float = 0.001  # metres per count of a 16UC1 image
    max_prev_age_s: float = 0.5  # an older plan is not fed back as T_p
    yaw_speed_min: float = 0.5  # m/s, below this the reference yaw is held (envs.controller)
    seed: int = 0
    # m/s, the commanded speeds the model was trained on (envs.env.EnvConfig.speed_range's default,
    # the data generator's); a command outside is clamped into it and the plan says so
    speed_range: tuple[float, float] = (3.0, 8.0)
    min_valid_fraction: float = 0.02  # a frame with fewer valid pixels is flagged in the plan

    def __post_init__(self):
        lo, hi = self.speed_range
        if not 0.0 <= lo <= hi:
            raise ValueError(f"RuntimeConfig.speed_range={self.speed_range!r} must satisfy 0 <= lo <= hi")


class Plan(NamedTuple):
    t0: float  # plan time 0, seconds on the node's clock
    ctrl_world: np.ndarray  # (8, 3)
    ctrl_ego: np.ndarray  # (8, 3), in the ego frame of t0
    origin: np.ndarray  # (3,) drone position at t0
    yaw: float  # drone heading at t0
    timing_ms: dict  # preprocess, inference, host
    warnings: tuple[str, ...] = ()  # e.g. speed_cmd clamped, a frame without valid depth


def _vector(name: str, x, n: int) -> np.ndarray:
    a = np.asarray(x, np.float64)
    if a.shape != (n,):
        raise PlannerInputError(f"{name} must have shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise PlannerInputError(f"{name} is not finite: {a.tolist()}")
    return a


def _scalar(name: str, x) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise PlannerInputError(f"{name} must be a number, got {x!r}") from None
    if not np.isfinite(v):
        raise PlannerInputError(f"{name} is not finite: {v}")
    return v


class OnboardPlanner:
    def __init__(self, backend, cfg: RuntimeConfig = RuntimeConfig(), depth_cfg=None):
        from fpjax.base.depth_preprocess import DepthConfig, preprocess_depth

        self.backend, self.cfg, self.model_cfg = backend, cfg, backend.model_cfg
        self.depth_cfg = depth_cfg or DepthConfig()
        self._preprocess = preprocess_depth
        self.horizon_s = self.model_cfg.horizon_s
        self.rng = np.random.default_rng(cfg.seed)
        self.last: Plan | None = None

    def reset(self) -> None:
        """Forget the previous plan (a new flight, or after a failsafe)."""
        self.last = None

    def preprocess(self, raw) -> np.ndarray:
        """Raw 16UC1 (counts) or 32FC1 (metres) frame -> (96, 160) float32 metres, 0 = invalid."""
        if not isinstance(raw, np.ndarray):
            raise PlannerInputError(f"depth must be a numpy array, got {type(raw).__name__}")
        if raw.dtype not in DEPTH_ENCODINGS:
            raise PlannerInputError(
                f"depth dtype {raw.dtype} unsupported: want uint16 (16UC1) or float32 (32FC1)"
            )
        if raw.shape != tuple(self.cfg.raw_hw):
            raise PlannerInputError(
                f"depth image has shape {raw.shape}, want {tuple(self.cfg.raw_hw)} (rows, cols)"
            )
        scale = self.cfg.depth_scale_m if raw.dtype == np.uint16 else 1.0
        return self._preprocess(raw, scale, self.depth_cfg)

    def _executing(self, t: float):
        """(a, j) of the executing plan at time t in the world frame; zeros without one in its horizon."""
        if self.last is None or not 0.0 <= t - self.last.t0 <= self.horizon_s:
            return np.zeros(3), np.zeros(3)
        tau = [t - self.last.t0]
        return tuple(derivative(self.last.ctrl_world, tau, r, self.horizon_s)[0] for r in (2, 3))

    def plan(self, t, raw_depth, pos, vel, quat, goal, speed_cmd, *, acc=None, jerk=None, goal_vel=None,
             goal_acc=None) -> Plan:  # fmt: skip
        """One replanning step at time ``t`` (s) from a raw frame and world-frame odometry and goal."""
        tic = time.perf_counter()
        t = _scalar("t", t)
        p, v, g = _vector("pos", pos, 3), _vector("vel", vel, 3), _vector("goal", goal, 3)
        q = _vector("quat", quat, 4)
        if np.linalg.norm(q) < 1e-6:
            raise PlannerInputError("quat has zero norm")
        speed = _scalar("speed_cmd", speed_cmd)
        if speed < 0:
            raise PlannerInputError(f"speed_cmd must be >= 0, got {speed}")
        warnings = []
        lo, hi = self.cfg.speed_range
        if not lo <= speed <= hi:
            # Outside the trained range the speed token is out of distribution and the length scale
            # L = speed * T puts the control points wherever it says (1e6 m/s: 350 km away).
            warnings.append(f"speed_cmd {speed:g} m/s clamped to the trained range [{lo:g}, {hi:g}]")
            speed = min(max(speed, lo), hi)
        a_exec, j_exec = self._executing(t)
        a = a_exec if acc is None else _vector("acc", acc, 3)
        j = j_exec if jerk is None else _vector("jerk", jerk, 3)
        vg = None if goal_vel is None else _vector("goal_vel", goal_vel, 3)
        ag = None if goal_acc is None else _vector("goal_acc", goal_acc, 3)
        depth = self.preprocess(raw_depth)
        valid, least = float(np.mean(depth > 0)), self.cfg.min_valid_fraction
        if valid < least:
            warnings.append(
                f"depth frame has {100 * valid:.1f} % valid pixels (< {100 * least:g} %):"
                " the planner sees no obstacles; check the camera"
            )
        t_pre = time.perf_counter()

        s = state_goal(p, v, a, j, q, g, vg, ag)
        yaw = float(yaw_of_quat(q / np.linalg.norm(q)))
        prev_ok = self.last is not None and 0.0 <= t - self.last.t0 <= self.cfg.max_prev_age_s
        prev = world_to_ego_points(self.last.ctrl_world, p, np.asarray(yaw)) if prev_ok else np.zeros((8, 3))
        inputs = {
            "depth": depth[None],
            "state_goal": s[None].astype(np.float32),
            "speed_cmd": np.asarray([speed], np.float32),
            "prev_ctrl": prev[None].astype(np.float32),
            "prev_valid": np.asarray([prev_ok]),
            "noise_action": self.rng.standard_normal((1, ms.N_FREE, 3)).astype(np.float32),
        }
        if self.model_cfg.video:
            shape = (1, *self.model_cfg.video_noise_shape)
            inputs["noise_video"] = self.rng.standard_normal(shape).astype(np.float32)
        t_in = time.perf_counter()
        free = np.asarray(self.backend(inputs), np.float64)[0]
        t_inf = time.perf_counter()

        if not np.all(np.isfinite(free)):
            raise FloatingPointError("the network returned non-finite control points; keeping the last plan")
        ctrl_ego = full_points(s[0:3], s[3:6], s[6:9], free, self.horizon_s)
        ctrl_world = ego_to_world_points(ctrl_ego, p, np.asarray(yaw))
        host_s = (t_in - t_pre) + (time.perf_counter() - t_inf)  # state, T_p and noise; completion
        timing = {"preprocess": 1e3 * (t_pre - tic), "inference": 1e3 * (t_inf - t_in), "host": 1e3 * host_s}
        self.last = Plan(t, ctrl_world, ctrl_ego, p, yaw, timing, tuple(warnings))
        return self.last

    def reference(self, t: float) -> FlatRef:
        """The newest plan's flat output at time ``t`` (s, same clock as ``plan``), world frame."""
        if self.last is None:
            raise RuntimeError("no plan yet: call plan() with a depth frame first")
        tau = min(max(float(t) - self.last.t0, 0.0), self.horizon_s)
        return flat_reference(
            self.last.ctrl_world, tau, self.last.yaw, self.horizon_s, self.cfg.yaw_speed_min
        )
