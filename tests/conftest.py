"""One persistent XLA compilation cache for the whole test session (and the subprocesses it starts).

Many tests compile the same closed loops, renderers and train steps from fresh closures; the
in-memory cache misses those, the persistent one (keyed by the compiled program) does not. A fresh
directory per session unless JAX_COMPILATION_CACHE_DIR is already set, so no run reads another's
entries; removed at the end. Set before anything imports JAX, which reads these variables once.
"""

import os
import shutil
import tempfile

_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="fpjax-tests-xla-cache-")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")


def pytest_sessionfinish(session, exitstatus):
    if _OWN_CACHE:
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
