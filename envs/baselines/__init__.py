"""Baseline planners that fly from onboard sensing only, re-implemented in the style of published systems.

`yopo`: reactive Bernstein motion primitives scored on the current depth image (in the style of YOPO).
`ego`: a fused local occupancy map, its distance field and gradient-based trajectory optimization
(in the style of EGO-Planner). Both are `envs.closed_loop.Planner`s, batched and jittable.
"""
