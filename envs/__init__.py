"""The simulator: MJX quadrotor, forests, depth camera, controller, expert, data generation."""

import contextlib
import io
import sys


def _import_mjx_quietly() -> None:
    """Import `mujoco.mjx` once, dropping its 'Failed to import warp' lines.

    MJX prints them to stdout whenever warp-lang is absent, which is the normal case here (the Warp
    renderer is the optional `warp` extra); they told users nothing and showed up on every `--help`.
    Anything else MJX prints at import still goes through.
    """
    if "mujoco.mjx" in sys.modules:
        return
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        import mujoco.mjx  # noqa: F401
    for line in buf.getvalue().splitlines():
        if not line.startswith(("Failed to import warp", "Failed to import mujoco_warp")):
            print(line)


_import_mjx_quietly()
