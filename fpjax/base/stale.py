"""Temporaries of dead writers: the host name and pid a temporary's name carries, and their removal.

A writer names its temporary after this host (`HOST`) and its pid; a later start removes those whose
writer no longer runs on this host (`remove_stale_temps`), and never a live writer's or another
host's (a shared file system). train.data's cache entries, train.latent_cache's arrays and
fpjax.base.shard_procs's frame buffers use it.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import sys

HOST = re.sub(r"[^A-Za-z0-9_.-]", "_", socket.gethostname()) or "host"


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's live process
    except (OverflowError, ValueError):
        return False  # no such pid can exist
    return True


def remove_stale_temps(directory: str, pattern: re.Pattern) -> list[str]:
    """Delete the temporaries in `directory` (names matching `pattern`, with groups host and pid)
    whose writer is dead: a pid of this host (or of an unnamed one) that no longer runs."""
    try:
        names = sorted(os.listdir(directory))
    except FileNotFoundError:
        return []
    removed = []
    for name in names:
        m = pattern.match(name)
        if m is None or m["host"] not in (None, HOST) or pid_alive(int(m["pid"])):
            continue
        path = os.path.join(directory, name)
        print(f"removing stale temporary {path} (its writer, pid {m['pid']}, is gone)", file=sys.stderr)
        if os.path.isdir(path) and not os.path.islink(path):
            shutil.rmtree(path, ignore_errors=True)
        else:
            try:
                os.remove(path)
            except FileNotFoundError:
                pass  # another process cleaned it first
        removed.append(path)
    return removed
