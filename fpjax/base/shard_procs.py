"""Shard writers in processes of their own, so that writing scales with cores.

One Python process writes far fewer flight-hours of depth per minute than the simulator flies on a
GPU (`mcap_shards.ShardWriter`: the message encoding holds the GIL, so writer threads do not add up;
`python -m envs.bench_writer` measures both ways). `WriterProcesses(n)` starts n spawned processes,
each owning at most one open ShardWriter at a time; envs.generate hands process p the samples of its
world slots (slot b to process b % n: no frame is shared between their shards), each distinct frame
once (`ShardWriter.add_frames`).

Frames travel through files on a RAM disk (/dev/shm where there is one, else the temp directory):
`frames_buffer(F)` hands out a memory-mapped (F, 96, 160) array the caller fills in place (the one
copy a gather makes anyway), the process maps it without copying and deletes it when written.
Pickling the frames through the pipe instead cost more than writing them.

Commands to a process go through a bounded queue drained by one thread in this process, which
blocks while its process is `depth` batches behind: back-pressure, so memory stays bounded and the
caller slows to the writers' pace only when they are the bottleneck. A process that fails reports
at once; the next call here raises WriterProcessError naming the process, its shard and the error.
`abort()` discards every open shard (temp files; complete shards stay).
"""

from __future__ import annotations

import itertools
import multiprocessing
import os
import queue
import re
import shutil
import tempfile
import threading

import numpy as np

from fpjax.base import stale

__all__ = ["WriterProcessError", "WriterProcesses"]


class WriterProcessError(RuntimeError):
    """A writer process failed or died; the message names the process, its shard and the error."""


def _serve(conn):
    """A writer process: open / add / close / abort commands for one ShardWriter at a time."""
    from fpjax.base import mcap_shards

    writer, failed, name = None, False, "no shard"
    while True:
        try:
            op, *args = conn.recv()
        except (EOFError, OSError):  # the parent is gone: drop the open shard (its temp file) and end
            if writer is not None:
                writer.abort()
            return
        try:
            if op == "open":
                writer, failed = mcap_shards.ShardWriter(**args[0]), False
                name = mcap_shards.shard_name(args[0].get("process_index", 0), args[0]["shard_index"])
            elif op == "add":
                fields, frames, index, stamp_ns, keys, true = args
                try:
                    if writer is not None and not failed:
                        writer.add_frames(fields, _load(frames), index, stamp_ns, keys, _load(true))
                finally:
                    for f in (frames, true):
                        if f is not None:
                            os.remove(f)
            elif op == "close":
                paths = writer.close() if writer is not None and not failed else []
                writer = None
                conn.send(("done", paths))
            elif op == "abort":
                if writer is not None:
                    writer.abort()
                writer = None
                conn.send(("done", []))
            elif op in ("sync", "exit"):
                conn.send(("done", []))
                if op == "exit":
                    return
        except Exception as e:  # reported now; this shard is dropped, later commands still served
            failed = True
            if writer is not None:
                writer.abort()
                writer = None
            conn.send(("error", f"{name}: {type(e).__name__}: {e}"))
            if op in ("close", "abort"):
                conn.send(("done", []))


_BUFFERS = re.compile(r"^fp-frames-(?P<host>.+)-(?P<pid>\d+)-[a-z0-9_]+$")  # mkdtemp's suffix has no "-"


def buffer_prefix(pid: int) -> str:
    """The name a WriterProcesses' buffer folder starts with: host and pid, so that a later start
    removes the folders of killed runs (fpjax.base.stale), which would hold RAM on a RAM disk."""
    return f"fp-frames-{stale.HOST}-{pid}-"


def _load(path):
    return None if path is None else np.load(path, mmap_mode="r")


class WriterProcesses:
    """n writer processes (module doc). Use as a context manager: an exception aborts every open
    shard and stops the processes; a normal exit waits for every command and raises any error."""

    def __init__(self, n: int, depth: int = 2):
        if n < 1:
            raise ValueError(f"WriterProcesses needs n >= 1, got {n}")
        ctx = multiprocessing.get_context("spawn")  # JAX in this process: forking it is unsafe
        ram = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
        stale.remove_stale_temps(ram or tempfile.gettempdir(), _BUFFERS)
        self._dir = tempfile.mkdtemp(prefix=buffer_prefix(os.getpid()), dir=ram)
        self._disk_dir = None  # where buffers go when the RAM disk is short (a container's 64 MB /dev/shm)
        self._names = itertools.count()
        self.written: list[str] = []
        self._errors: list[str] = []
        self._lock = threading.Lock()
        self._procs, self._conns, self._queues, self._threads = [], [], [], []
        for p in range(n):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_serve, args=(child,), daemon=True, name=f"shard-writer-{p}")
            proc.start()
            child.close()
            q = queue.Queue(maxsize=depth)
            thread = threading.Thread(target=self._pump, args=(p, parent, q), daemon=True)
            thread.start()
            self._procs.append(proc)
            self._conns.append(parent)
            self._queues.append(q)
            self._threads.append(thread)

    def __len__(self) -> int:
        return len(self._procs)

    def _note(self, p: int, reply) -> bool:
        """Record a reply of process p; True if it ends a close / abort / sync / exit."""
        kind, value = reply
        with self._lock:
            if kind == "error":
                self._errors.append(f"shard writer process {p}: {value}")
                return False
            self.written += value
        return True

    def _pump(self, p: int, conn, q: queue.Queue):
        dead = False
        while True:
            item = q.get()
            try:
                if item is None:
                    return
                if dead:  # its commands are consumed so that join() returns; the error is on record
                    continue
                while conn.poll():
                    self._note(p, conn.recv())
                conn.send(item)
                if item[0] in ("close", "abort", "sync", "exit"):
                    while not self._note(p, conn.recv()):
                        pass
            except (EOFError, OSError) as e:
                dead = True
                self._procs[p].join(timeout=5)
                code = self._procs[p].exitcode
                with self._lock:
                    self._errors.append(
                        f"shard writer process {p} died ({type(e).__name__}; exit code {code})"
                    )
            finally:
                q.task_done()

    def _raise(self):
        with self._lock:
            if self._errors:
                raise WriterProcessError("; ".join(self._errors))

    def _put(self, p: int, item):
        self._raise()
        self._queues[p].put(item)

    def open(self, p: int, **writer_kwargs):
        """Process p opens ShardWriter(**writer_kwargs) (shard_index required: one shard each)."""
        if writer_kwargs.get("shard_index") is None:
            raise ValueError("WriterProcesses.open needs shard_index= (each process writes its own shard)")
        self._put(p, ("open", writer_kwargs))

    def frames_buffer(self, n_frames: int) -> np.memmap:
        """A (n_frames, 96, 160) float32 array on the RAM disk for `add` to hand over without a copy;
        in the temp directory instead where the RAM disk has less than twice its size free (writing
        past a full tmpfs through a memory map kills the process with SIGBUS)."""
        need = n_frames * 96 * 160 * 4
        st = os.statvfs(self._dir)
        where = self._dir
        if st.f_bavail * st.f_frsize < 2 * need + (64 << 20):
            if self._disk_dir is None:
                stale.remove_stale_temps(tempfile.gettempdir(), _BUFFERS)
                self._disk_dir = tempfile.mkdtemp(prefix=buffer_prefix(os.getpid()))
            where = self._disk_dir
        path = os.path.join(where, f"{next(self._names)}.npy")
        return np.lib.format.open_memmap(path, "w+", np.float32, (n_frames, 96, 160))

    def _handover(self, frames):
        if frames is None:
            return None
        ours = (self._dir, self._disk_dir)
        if not (isinstance(frames, np.memmap) and os.path.dirname(str(frames.filename)) in ours):
            buf = self.frames_buffer(len(frames))
            buf[...] = frames
            frames = buf
        frames.flush()
        return str(frames.filename)

    def add(
        self, p: int, fields, frames_Fx96x160, index_Bx9, stamp_ns=None, frame_keys=None, true_frames=None
    ):
        """Process p's ShardWriter.add_frames with these arguments (queued; blocks when it is behind).
        Frames from `frames_buffer` go over as they are (do not touch them afterwards); others are
        copied into one first."""
        frames, true = self._handover(frames_Fx96x160), self._handover(true_frames)
        self._put(p, ("add", fields, frames, index_Bx9, stamp_ns, frame_keys, true))

    def close(self, p: int):
        """Process p finishes its shard (its path joins `written` when done)."""
        self._put(p, ("close",))

    def sync(self):
        """Wait until every process has done every command so far (and is up: a spawned process
        imports for seconds before its first)."""
        for p in range(len(self)):
            self._put(p, ("sync",))
        self.join()

    def join(self) -> list[str]:
        """Wait until every command is done; raise the first errors; -> every shard written."""
        for q in self._queues:
            q.join()
        self._raise()
        return sorted(self.written)

    def abort(self):
        """Discard every open shard and stop the processes (errors are not raised)."""
        for p, q in enumerate(self._queues):
            if self._procs[p].is_alive():
                q.put(("abort",))
        self.shutdown(timeout=30)

    def shutdown(self, timeout: float = 60):
        for p, q in enumerate(self._queues):
            if self._procs[p].is_alive():
                q.put(("exit",))
            q.put(None)
        for t in self._threads:
            t.join(timeout=timeout)
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
        for c in self._conns:
            c.close()
        for d in (self._dir, self._disk_dir):  # buffers of batches never written
            if d is not None:
                shutil.rmtree(d, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.abort()
            return
        try:
            self.join()
        finally:
            self.shutdown()
