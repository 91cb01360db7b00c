"""The device mesh that data-parallel work shards over, and multi-host start-up.

Shared by training (train.loop) and data generation (envs.generate): both shard their batch (or worlds)
over DATA_AXIS of the same one-axis mesh.
"""

from __future__ import annotations

import os

import jax
from jax.sharding import AxisType

DATA_AXIS = "data"


def maybe_initialize_distributed() -> None:
    """Multi-host: call jax.distributed.initialize when the launcher set the settings.

    Reads FLOWPILOT_COORDINATOR (host:port), FLOWPILOT_NUM_PROCESSES and FLOWPILOT_PROCESS_ID.
    """
    addr = os.environ.get("FLOWPILOT_COORDINATOR")
    if not addr or jax.distributed.is_initialized():  # a pipeline's later stages find it done
        return
    try:
        nproc = int(os.environ["FLOWPILOT_NUM_PROCESSES"])
        pid = int(os.environ["FLOWPILOT_PROCESS_ID"])
    except (KeyError, ValueError) as err:
        raise ValueError(
            "FLOWPILOT_COORDINATOR is set, so FLOWPILOT_NUM_PROCESSES and FLOWPILOT_PROCESS_ID must be "
            f"integers too ({err})"
        ) from None
    jax.distributed.initialize(coordinator_address=addr, num_processes=nproc, process_id=pid)


def data_mesh(devices=None):
    """1-D mesh over all devices (or `devices`). Auto axis types: XLA propagates the batch sharding
    through vmapped env and model code without sharding annotations inside."""
    devices = jax.devices() if devices is None else list(devices)
    return jax.make_mesh((len(devices),), (DATA_AXIS,), (AxisType.Auto,), devices=devices)


def local_world_mesh(worlds: int, what: str):
    """The mesh of this process's devices for `worlds` parallel simulations (each process flies and
    writes its own worlds), after joining a multi-host run; refuses a count they do not divide,
    naming `what` (the config field)."""
    maybe_initialize_distributed()
    if worlds % jax.local_device_count():
        raise ValueError(f"{what}={worlds} is not divisible by {jax.local_device_count()} local devices")
    return data_mesh(jax.local_devices())
