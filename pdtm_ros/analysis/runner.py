"""Many independent tests as Dask tasks (`pdtm study`, `pdtm sweep`, and any search built on them).

:func:`run_tasks` evaluates a list of :class:`Task` s on a ``dask.distributed`` cluster and returns their
results **in task order**, so the outcome does not depend on how many workers there are or in which
order they finish: each task carries everything it depends on (its config, its noise seed), nothing is
drawn from a shared generator.  A worker that dies mid-task loses nothing: the scheduler runs its tasks
again elsewhere (``distributed.scheduler.allowed-failures`` deaths per task, 3 by default).

The cluster: :func:`cluster` starts a ``LocalCluster`` sized to the machine (one single-threaded worker
process per core: the compiled kernels hold the GIL), every server bound to 127.0.0.1 and no dashboard;
or connects to an existing scheduler (``tcp://HOST:PORT``, e.g. `dask scheduler` + `dask worker` on
other machines: each needs this package installed).

Partial results: with a :class:`TaskStore` each task's result is written to ``DIR/<key>.pkl`` as it
arrives (atomically), next to ``DIR/manifest.json`` (what was asked for).  Run again with the same
store and manifest, only the missing tasks run (``--resume OUT``); a different manifest is refused.
"""
from __future__ import annotations

import json
import os
import pickle
import re
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from pdtm_ros.params.config import ConfigError
from pdtm_ros.io.files import write_atomic, write_text_atomic

_KEY = re.compile(r"^[A-Za-z0-9_.=+-]+$")


@dataclass(frozen=True)
class Task:
    """``fn(*args)`` under a unique, file-name-safe ``key``; ``fn`` must be importable (module level)."""

    key: str
    fn: Callable
    args: tuple = field(default_factory=tuple)

    def __post_init__(self):
        if not _KEY.match(self.key):
            raise ValueError(f"task key {self.key!r}: letters, digits and _ . = + - only")


class TaskStore:
    """The results of a set of tasks on disk, one file per task, written as they come."""

    def __init__(self, path: Path, manifest: dict, resume: bool):
        self.path = Path(path)
        self.manifest = json.loads(json.dumps(manifest, default=str))  # as it reads back
        mfile = self.path / "manifest.json"
        if resume:
            if not mfile.is_file():
                raise ConfigError(f"--resume: {self.path.parent} holds no partial results ({mfile} is missing): "
                                  "give the --out of a study or sweep that was stopped")
            stored = json.loads(mfile.read_text())
            diff = sorted(k for k in set(stored) | set(self.manifest) if stored.get(k) != self.manifest.get(k))
            if diff:
                raise ConfigError(f"--resume {self.path.parent}: it was started with other settings ({', '.join(diff)} "
                                  "differ): repeat the options it was started with, or choose a new --out")
        elif mfile.exists():
            raise ConfigError(f"--out {self.path.parent}: it already holds partial results ({self.path}): add "
                              f"--resume {self.path.parent} to continue, or choose another --out")

    def open(self) -> None:
        """Create the store (manifest first); call once the inputs are known to be good."""
        self.path.mkdir(parents=True, exist_ok=True)
        mfile = self.path / "manifest.json"
        if not mfile.exists():
            write_text_atomic(mfile, json.dumps(self.manifest, indent=2) + "\n")

    def load(self, keys) -> dict[str, Any]:
        """The stored results of those keys that have one."""
        out = {}
        for key in keys:
            f = self.path / f"{key}.pkl"
            if f.is_file():
                out[key] = pickle.loads(f.read_bytes())
        return out

    def save(self, key: str, value: Any) -> None:
        data = pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
        write_atomic(self.path / f"{key}.pkl", lambda tmp: Path(tmp).write_bytes(data))


def default_workers() -> int:
    """One worker per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


@contextmanager
def cluster(scheduler: str | None = None, workers: int | None = None) -> Iterator[Any]:
    """A ``distributed.Client``: on ``scheduler`` (``tcp://HOST:PORT``) or on a new LocalCluster of
    ``workers`` single-threaded processes (default :func:`default_workers`) bound to 127.0.0.1."""
    import logging

    import dask
    from distributed import Client, LocalCluster

    if scheduler:
        if not re.match(r"^(tcp|tls|ws|wss|inproc)://[^\s/]+$", scheduler):
            raise ConfigError(f"--scheduler {scheduler!r}: expected a Dask scheduler address, tcp://HOST:PORT")
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"--scheduler {scheduler}: no Dask scheduler answers there ({exc.__class__.__name__}): "
                              "start one (`dask scheduler --host 127.0.0.1` and `dask worker ADDRESS`) or leave "
                              "--scheduler out to use this machine") from None
        try:
            yield client
        finally:
            client.close()
        return
    n = workers or default_workers()
    if n < 1:
        raise ConfigError(f"--workers {n}: at least 1")
    # forked workers start with what this process has imported (numba, the loaded kernels): ~0.1 s
    # each instead of 2-6 s for a spawned interpreter that imports everything again
    with dask.config.set({"distributed.worker.multiprocessing-method": "fork"}), \
            LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                         dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR) as lc, Client(lc) as client:
        yield client


def run_tasks(tasks: list[Task], client, store: TaskStore | None = None,
              progress: Callable[[int], None] | None = None, retries: int = 1) -> list[Any]:
    """The results of ``tasks`` in their order.  Tasks already in ``store`` are not run again (they count
    towards ``progress(1)``, called once per task done); every new result is saved as it arrives.  A task
    that raises ends the whole run with its exception (after ``retries`` more tries); the results that
    came in before stay in the store."""
    from distributed import as_completed

    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        raise ValueError("task keys must be unique")
    if store is not None:
        store.open()
    done = store.load(keys) if store is not None else {}
    if progress and done:
        progress(len(done))
    run_id = uuid.uuid4().hex[:8]  # keys unique on a shared cluster
    futures = {client.submit(t.fn, *t.args, key=f"pdtm-{run_id}-{t.key}", pure=False, retries=retries): t.key
               for t in tasks if t.key not in done}
    try:
        for fut in as_completed(list(futures)):
            key = futures[fut]
            value = fut.result()  # re-raises a task's exception
            done[key] = value
            if store is not None:
                store.save(key, value)
            fut.release()
            if progress:
                progress(1)
    except BaseException:
        client.cancel(list(futures))
        raise
    return [done[k] for k in keys]


def command_store(opts, out: Path, manifest: dict) -> TaskStore:
    """The partial results of a study or sweep in OUT/tasks (``opts.resume``, ``--resume OUT``: continue them)."""
    return TaskStore(out / "tasks", manifest, resume=bool(opts.resume))


def command_out(opts, kind: str) -> Path:
    """A study's or sweep's output directory: ``--resume OUT``, ``--out`` or bags/KIND-<time>."""
    import time

    if opts.resume:
        return Path(opts.resume)
    return Path(opts.out) if opts.out else Path("bags") / f"{kind}-{time.strftime('%Y%m%d-%H%M%S')}"
