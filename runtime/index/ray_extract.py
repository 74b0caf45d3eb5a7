"""``--engine ray``: describe the resumable shards of nightloc-index with Ray actors.

Each of K actors builds one :class:`Describer` (the model is loaded once per actor) and runs
:func:`shards.describe_shard` on the shards it is given; the driver writes every shard file as
its result arrives (so an interrupted build keeps them) and calls ``done`` for the progress
bar. Results are plain arrays, so the work folder needs no shared filesystem, but the images
(and the model folder) must be readable by every worker at the path the driver sees: on one
machine that is always true, on a cluster mount them at the same place on every node and
install nightloc there. The shard descriptors equal a local build's bit for bit (same
Describer, same model and precision; onnxruntime's thread count does not change the bits, see
tests/test_extract_ray.py), so the final index is byte-identical.

Ray is imported inside functions only: the runtime without the ``[ray]`` extra is unaffected.
"""

from __future__ import annotations

import collections
import logging
import os
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import click
import numpy as np

from ..core.errors import NightlocError
from ..core.records import ImageRecord
from ..describe.describer import Describer
from . import shards

RAY_HINT = "engine ray needs ray: pip install 'nightloc[ray]'"
#: resubmissions of a shard whose worker died (crash, OOM kill, lost node) before giving up
DEFAULT_RETRIES = 3
#: object store of a local instance: a few shards of descriptors in flight need a few MiB
STORE_BYTES = 512 * 2**20
#: below this much free /dev/shm the object store goes to the temporary directory
MIN_SHM_STORE_BYTES = 128 * 2**20
#: Ray's own floor (ray_constants.OBJECT_STORE_MINIMUM_MEMORY_BYTES)
RAY_MIN_STORE_BYTES = 75 * 2**20


def check_available() -> None:
    """A one-line NightlocError when ray cannot be imported (before any work)."""
    try:
        import ray  # noqa: F401
    except ImportError:
        raise NightlocError(RAY_HINT) from None


# -- sizing (pure, tested without Ray) -------------------------------------------------------
@dataclass(frozen=True)
class ActorPlan:
    """How many actors, with how many onnxruntime threads each, and the note to print (if any)."""

    actors: int
    threads: int
    note: str | None = None


def plan_actors(cpus: int, asked: int | None, threads: int | None, jobs: int) -> ActorPlan:
    """K actors on a cluster of ``cpus`` CPUs: ``asked`` or cpus - 1, at least 1, below ``cpus``
    when ``cpus`` > 1 (one CPU stays for the driver and Ray; a pool that takes every CPU is the
    setting that hangs in ray issue 44687), and no more than there are ``jobs``. Threads per actor:
    ``threads`` if given, else cpus // K, at least 1."""
    cpus = max(1, int(cpus))
    limit = max(1, cpus - 1)
    note = None
    if asked is None:
        k = limit
    elif asked > limit and cpus > 1:
        k = limit
        note = (
            f"note: --actors {asked} would take every CPU of the Ray cluster ({cpus}): using {k} "
            "(one CPU stays for the driver and Ray)"
        )
    else:
        k = max(1, int(asked))
    k = max(1, min(k, jobs))
    return ActorPlan(k, int(threads) if threads else max(1, cpus // k), note)


@dataclass(frozen=True)
class StorePlan:
    """Object store of a local Ray instance: its size, its directory (None: Ray's /dev/shm) and a note."""

    bytes: int
    plasma_directory: str | None = None
    note: str | None = None


def plan_object_store(shm_free: int | None, tmp: str | None = None) -> StorePlan:
    """Size the object store to what is free in /dev/shm (``shm_free``; None: not Linux).

    Ray 2.61 sizes the store at 30 % of the free memory and, when /dev/shm cannot hold that,
    warns and moves it to its temporary directory (or refuses above 10 GB). Descriptor shards need
    far less, so the store is :data:`STORE_BYTES`, shrunk to 90 % of the free /dev/shm (it stays
    in shared memory, quietly); with less than :data:`MIN_SHM_STORE_BYTES` free (Docker's default
    64 MiB) it goes explicitly to the temporary directory, with a one-line note.
    """
    if shm_free is None:
        return StorePlan(STORE_BYTES)
    fit = int(0.9 * shm_free)
    if fit >= MIN_SHM_STORE_BYTES:
        return StorePlan(min(STORE_BYTES, fit))
    where = tmp or tempfile.gettempdir()
    note = (
        f"note: /dev/shm has only {shm_free / 2**20:.0f} MiB free: Ray's object store "
        f"({STORE_BYTES // 2**20} MiB) goes to {where} (slower than shared memory; enough for "
        "descriptor shards)"
    )
    return StorePlan(STORE_BYTES, where, note)


def shm_free_bytes() -> int | None:
    """Free bytes of /dev/shm (None off Linux or without it)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        st = os.statvfs("/dev/shm")
    except OSError:
        return 0
    return st.f_bavail * st.f_frsize


# -- the worker ------------------------------------------------------------------------------
class _Window(Sequence[Any]):
    """Items ``lo:lo+len(items)`` of a longer sequence, indexed by their position in it."""

    def __init__(self, items: Sequence[Any], lo: int) -> None:
        self.items, self.lo = list(items), lo

    def __len__(self) -> int:
        return self.lo + len(self.items)

    def __getitem__(self, i: Any) -> Any:
        return self.items[i - self.lo]


def _portable_error(e: NightlocError) -> tuple[Any, ...]:
    """A NightlocError as (class, args, attributes): nightloc errors whose ``__init__`` takes other
    arguments than the message (FormatError) do not survive plain pickling."""
    return (type(e), e.args, dict(vars(e)))


def _rebuild_error(cls: type, args: tuple[Any, ...], state: dict[str, Any]) -> NightlocError:
    err = cls.__new__(cls)
    err.args = args
    err.__dict__.update(state)
    return err


class ShardWorker:
    """The body of one Ray actor: one Describer, then any number of shards.

    A nightloc error (a strict-mode bad image, a model that does not load on this node) comes back
    as a value, so the driver raises the same error; a crash of the process is Ray's to report.
    """

    def __init__(self, model_dir: str, precision: str, threads: int, cwd: str | None = None) -> None:
        if cwd is not None and os.path.isdir(cwd):
            os.chdir(cwd)  # the driver's: relative paths mean what they mean to it
        self.error: tuple[Any, ...] | None = None
        self.describer: Describer | None = None
        try:
            self.describer = Describer(model_dir, precision=precision, threads=threads)
        except NightlocError as e:
            self.error = _portable_error(e)

    def describe(
        self, number: int, lo: int, recs: list[ImageRecord], bins: list[str], strict: bool
    ) -> dict[str, Any]:
        """``{"shard": arrays}`` of records ``lo:lo+len(recs)``, or ``{"error": ...}``."""
        if self.error is not None:
            return {"error": self.error}
        assert self.describer is not None
        try:
            shard = shards.describe_shard(
                self.describer, _Window(recs, lo), _Window(bins, lo), lo, lo + len(recs), strict
            )
        except NightlocError as e:
            return {"error": _portable_error(e)}
        return {"shard": shard}


# -- the driver ------------------------------------------------------------------------------
def _echo(msg: str) -> None:
    click.echo(msg, err=True)


def _start(address: str | None) -> bool:
    """Connect to ``address`` or start a local instance; False when Ray was already running here."""
    import ray

    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None
    quiet = {"logging_level": logging.WARNING, "include_dashboard": False}
    try:
        if address:
            ray.init(address=address, **quiet)
        else:
            store = plan_object_store(shm_free_bytes())
            if store.note:
                _echo(store.note)
            extra = {"_plasma_directory": store.plasma_directory} if store.plasma_directory else {}
            ray.init(
                address="local",  # never a cluster that ``ray start`` left on this machine
                num_cpus=os.cpu_count() or 1,
                object_store_memory=store.bytes,
                **quiet,
                **extra,
            )
    except (ConnectionError, RuntimeError, ValueError) as e:
        what = f"connect to {address}" if address else "start a local instance"
        raise NightlocError(f"ray: cannot {what} ({_first_line(e)})") from None
    return True


def _died(e: BaseException) -> bool:
    """A failure of the worker process (not of the work): worth running the shard again."""
    import ray.exceptions as rex

    return isinstance(
        e, (rex.RayActorError, rex.WorkerCrashedError, rex.ObjectLostError, rex.OutOfMemoryError)
    )


def describe_shards(
    spec: shards.DescribeSpec,
    recs: Sequence[ImageRecord],
    bins: Sequence[str],
    todo: Sequence[shards.ShardJob],
    done: Callable[[shards.ShardJob], None],
    *,
    address: str | None = None,
    actors: int | None = None,
    retries: int = DEFAULT_RETRIES,
    worker_cls: type = ShardWorker,
) -> None:
    """Describe the ``todo`` shards on Ray actors, writing each shard file as it arrives.

    ``address``: a cluster (``auto``: the running one; default ``$RAY_ADDRESS``, else a local
    instance sized to this machine, shut down at the end). A Ray already initialised in this
    process is reused and left running. ``actors``: see :func:`plan_actors`. A shard whose worker
    died is run again on a fresh actor, up to ``retries`` times; a nightloc error (a bad image
    with ``strict``) is raised as itself, and a bug in the worker as Ray's RayTaskError.
    ``worker_cls``: the actor's class (a :class:`ShardWorker`; tests use it to crash one).
    """
    if not todo:
        return
    check_available()
    import ray

    started = _start(address)
    handles: dict[int, Any] = {}
    try:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        plan = plan_actors(cpus, actors, spec.threads, len(todo))
        if plan.note:
            _echo(plan.note)
        cwd = os.getcwd()  # relative model and image paths mean on the workers what they mean here
        remote = ray.remote(worker_cls).options(num_cpus=1, max_restarts=0, scheduling_strategy="SPREAD")

        def new_actor() -> Any:
            return remote.remote(spec.model_dir, spec.precision, plan.threads, cwd)

        handles.update({slot: new_actor() for slot in range(plan.actors)})
        _run(ray, handles, new_actor, recs, bins, todo, done, spec.strict, retries)
    finally:
        for h in handles.values():  # the shards already written stay; in-flight ones are dropped
            try:
                ray.kill(h)
            except Exception:  # a lost connection must not hide the first error
                pass
        if started:
            ray.shutdown()


def _run(
    ray: Any,
    handles: dict[int, Any],
    new_actor: Callable[[], Any],
    recs: Sequence[ImageRecord],
    bins: Sequence[str],
    todo: Sequence[shards.ShardJob],
    done: Callable[[shards.ShardJob], None],
    strict: bool,
    retries: int,
) -> None:
    """The submit/wait loop: one shard per idle actor, results written in the order they come."""
    queue = collections.deque((job, 0) for job in todo)
    idle = collections.deque(handles)
    pending: dict[Any, tuple[int, shards.ShardJob, int]] = {}
    while queue or pending:
        while queue and idle:
            slot = idle.popleft()
            job, attempt = queue.popleft()
            ref = handles[slot].describe.remote(
                job.number, job.lo, list(recs[job.lo : job.hi]), list(bins[job.lo : job.hi]), strict
            )
            pending[ref] = (slot, job, attempt)
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
        for ref in ready:
            slot, job, attempt = pending.pop(ref)
            try:
                out = ray.get(ref)
            except Exception as e:
                if not _died(e):
                    raise
                if attempt >= retries:
                    raise NightlocError(
                        f"{job.path}: shard {job.number} failed {attempt + 1} times on Ray workers "
                        f"({_first_line(e)})"
                    ) from None
                _echo(
                    f"note: shard {job.number}: its Ray worker died ({_first_line(e)}); "
                    f"running it again on a new actor ({attempt + 1}/{retries})"
                )
                ray.kill(handles[slot])
                handles[slot] = new_actor()
                queue.appendleft((job, attempt + 1))
                idle.append(slot)
                continue
            if "error" in out:
                raise _rebuild_error(*out["error"])
            shards.write_shard(job, {k: np.asarray(v) for k, v in out["shard"].items()})
            done(job)
            idle.append(slot)


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0]}" if text else type(e).__name__
