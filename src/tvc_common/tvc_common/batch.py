"""Batches of independent items: in this process, in local worker processes, or on a cluster.

One map-style call for every batch of the suite (the diagnosis's re-simulations, the
reference rig's recordings, the benchmarks' campaigns and cases)::

    results = run_batch(simulate_one, items, jobs=4)                  # local processes
    results = run_batch(simulate_one, items, scheduler="tcp://head:8786")   # Dask cluster
    for r in results:
        if isinstance(r, Failed):
            print(f"error: {r.name}: {r.error}", file=sys.stderr)

The results come in item order, whatever order the items finished in. An item whose
function raised is a :class:`Failed` in its place (one line, the traceback kept apart): the
others go on, and the caller reports it. ``jobs=1`` without a scheduler runs the items here,
one after the other (no pool, nothing pickled); ``jobs > 1`` in that many local worker
processes; ``scheduler`` (``"tcp://host:port"``) on an existing Dask distributed cluster,
an engine its users run already rather than one of ours (``distributed`` is imported only
then). On a cluster the workers must import the project: start them with this workspace on
their ``PYTHONPATH`` (``source scripts/env.sh``, and the repository root for ``bench``).

Determinism: the engine and the number of workers change where an item runs, never what
it computes. Every random draw of an item must come from the item itself (a seed in it, or a
``numpy.random.SeedSequence`` spawned per item), never from a worker's state; the function
must not depend on what ran before it in the same process.
"""

from __future__ import annotations

import pickle
import traceback
import uuid
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any, Callable, List, Optional, Sequence, Tuple

from tvc_common.errors import UnusableInput
from tvc_common.progress import Progress

__all__ = ["BatchError", "Failed", "check_scheduler", "failures", "run_batch"]

#: Wall seconds to reach a scheduler, and then to wait for its first worker.
CONNECT_TIMEOUT = 20.0


class BatchError(UnusableInput):
    """The batch cannot run at all (no scheduler at that address, no dask installed, no
    worker); the message is one line saying what to do."""


@dataclass
class Failed:
    """An item whose function raised (or whose worker died): its place in the results.

    Attributes
    ----------
    index : the item's position in ``items``.
    name : the item's name (``names``, default its index).
    error : one line, ``"ExceptionType: message"``.
    detail : the traceback as text (for a log; not for the one-line report).
    exception : the exception itself where it could be carried back (else None).
    """

    index: int
    name: str
    error: str
    detail: str = ""
    exception: Optional[BaseException] = None

    def reraise(self) -> None:
        """Raise the item's exception here (a :class:`BatchError` with :attr:`error` when
        it could not be carried back)."""
        if self.exception is not None:
            raise self.exception
        raise BatchError(f"{self.name}: {self.error}")


def failures(results: Sequence[Any]) -> List[Failed]:
    """The :class:`Failed` items of ``results``, in item order."""
    return [r for r in results if isinstance(r, Failed)]


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _call(fn: Callable[[Any], Any], item: Any) -> Tuple[bool, Any]:
    """``fn(item)`` where the item runs (here or in a worker): ``(True, result)``, or
    ``(False, (one line, traceback, exception or None))``. The exception travels back only
    if it pickles: a worker's reply that cannot be unpickled would lose the item."""
    try:
        return True, fn(item)
    except Exception as exc:  # one item's failure is its result, not the batch's
        detail = traceback.format_exc()
        try:
            pickle.loads(pickle.dumps(exc))
            carried: Optional[BaseException] = exc
        except Exception:
            carried = None
        return False, (_one_line(exc), detail, carried)


def run_batch(fn: Callable[[Any], Any], items: Sequence[Any], *, jobs: int = 1,
              scheduler: Optional[str] = None, progress: Optional[Progress] = None,
              names: Optional[Sequence[str]] = None, work: Optional[Sequence[float]] = None,
              on_result: Optional[Callable[[int, Any], None]] = None, start: str = "spawn",
              fresh: bool = False) -> List[Any]:
    """``[fn(item) for item in items]``, the items in parallel; a failure is a :class:`Failed`.

    Parameters
    ----------
    fn : a module-level function of one item (pickled by reference to the workers; its
        result is pickled back).
    items : the items; each must pickle (unless serial).
    jobs : local worker processes (1: this process, one item after the other, unless
        ``fresh``). Ignored with a ``scheduler`` (the cluster's workers decide).
    scheduler : a Dask distributed scheduler's address (``tcp://host:port``); None: local.
    progress : told of each item: :meth:`~tvc_common.progress.Progress.start` when it starts
        (serial only; in parallel only finishing is seen here), ``done`` when it finishes.
        Its ``parallel`` is set to the workers in use.
    names : each item's name, for ``progress`` and :class:`Failed` (default its index).
    work : each item's weight for ``progress`` (default 1 each).
    on_result : called here as ``on_result(index, result)`` as each item finishes (in the
        order they finish; a result may be a :class:`Failed`), before ``progress.done``.
    start : how local workers start, ``"spawn"`` (a fresh interpreter) or ``"fork"`` (a copy
        of this process: compiled kernels and imports inherited, cheap to start).
    fresh : a new local process per item, even with ``jobs=1`` (an item's peak memory is its
        own); needs ``start="spawn"``. Local only: a cluster's workers live on.

    Returns
    -------
    list : one entry per item, in item order: ``fn(item)``, or a :class:`Failed`.

    Raises
    ------
    BatchError : the batch cannot start (scheduler unreachable or without workers, dask not
        installed, ``fresh`` with ``fork``).
    """
    items = list(items)
    n = len(items)
    names = [str(i) for i in range(n)] if names is None else [str(s) for s in names]
    weights = [1.0] * n if work is None else [float(w) for w in work]
    if len(names) != n or len(weights) != n:
        raise ValueError("run_batch: names and work need one entry per item")
    results: List[Any] = [None] * n

    def finish(i: int, ok: bool, value: Any) -> None:
        results[i] = value if ok else Failed(i, names[i], *value)
        if on_result is not None:
            on_result(i, results[i])
        if progress is not None:
            progress.done(names[i], work=weights[i])

    if n == 0:
        return results
    if scheduler:
        _on_cluster(scheduler, fn, items, names, progress, finish)
    elif int(jobs) <= 1 and not fresh:
        for i, item in enumerate(items):
            if progress is not None:
                progress.start(names[i], work=weights[i])
            finish(i, *_call(fn, item))
    else:
        _local_pool(fn, items, min(max(1, int(jobs)), n), start, fresh, progress, finish)
    return results


def _local_pool(fn, items, workers: int, start: str, fresh: bool, progress, finish) -> None:
    """The items in ``workers`` local processes; a worker that dies fails its items."""
    if fresh and start == "fork":
        raise BatchError("run_batch: fresh=True needs start='spawn' (a forked worker is "
                         "not a fresh process)")
    if progress is not None:
        progress.parallel = workers
    with ProcessPoolExecutor(workers, mp_context=get_context(start),
                             max_tasks_per_child=1 if fresh else None) as pool:
        futures = {pool.submit(_call, fn, item): i for i, item in enumerate(items)}
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                ok, value = fut.result()
            except Exception as exc:   # the worker died (BrokenProcessPool), or the reply
                ok, value = False, (f"worker process: {_one_line(exc)}",       # did not
                                    traceback.format_exc(), None)              # unpickle
            finish(i, ok, value)


def _client(address: str):
    """A Dask client of the scheduler at ``address`` with at least one worker, or
    :class:`BatchError`."""
    try:
        from distributed import Client
    except ImportError as exc:
        raise BatchError(f"--scheduler {address}: dask distributed is not installed "
                         f"({exc}); install it with scripts/setup.sh (requirements.txt)")
    try:
        client = Client(address, timeout=f"{CONNECT_TIMEOUT:g}s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise BatchError(f"--scheduler {address}: cannot connect ({_one_line(exc)}); start "
                         "one with `dask scheduler` and its workers with `dask worker "
                         "ADDRESS`, or drop --scheduler")
    try:
        client.wait_for_workers(1, timeout=CONNECT_TIMEOUT)
    except (OSError, TimeoutError) as exc:
        client.close()
        raise BatchError(f"--scheduler {address}: no worker joined within "
                         f"{CONNECT_TIMEOUT:g} s ({_one_line(exc)}); start them with `dask "
                         f"worker {address}`")
    return client


def check_scheduler(address: str) -> int:
    """Connect to the Dask scheduler at ``address`` and return its workers' threads (the
    items that run at once there); :class:`BatchError` when it cannot be used."""
    client = _client(address)
    try:
        return _threads(client)
    finally:
        client.close()


def _threads(client) -> int:
    workers = client.scheduler_info().get("workers", {}).values()
    return max(1, sum(int(w.get("nthreads", 1)) for w in workers))


def _on_cluster(address: str, fn, items, names, progress, finish) -> None:
    """The items as tasks of a Dask cluster; a task lost with its worker fails its item."""
    from distributed import as_completed as dask_completed

    client = _client(address)
    try:
        if progress is not None:
            progress.parallel = _threads(client)
        # pure=False: the same item twice is two runs; the keys are this batch's own
        batch = uuid.uuid4().hex[:12]
        futures = {client.submit(_call, fn, item, key=f"tvc-batch-{batch}-{i}",
                                 pure=False): i for i, item in enumerate(items)}
        for fut in dask_completed(list(futures), loop=client.loop):
            i = futures[fut]
            try:
                ok, value = fut.result()
            except Exception as exc:  # the worker died (KilledWorker), or (de)serialisation
                ok, value = False, (f"cluster: {_one_line(exc)}", traceback.format_exc(),
                                    None)
            finish(i, ok, value)
            fut.release()
    finally:
        client.close()
