"""Worker processes for shard writers, and stopping them cleanly.

``run_tasks`` runs tasks (one shard each) in ``spawn`` worker processes (forked children of a process that
initialised taichi hang) and hands each result to the parent as it arrives. Stopping, however it comes:

- SIGINT or SIGTERM to the parent: :class:`StopSignals` records the signal; the parent sends SIGTERM to every
  worker (queued tasks are never started), waits up to ``GRACE_S`` seconds for them to exit (then SIGKILLs the
  rest) and raises :class:`Interrupted`. Results that arrive meanwhile are still handed over.
- SIGINT or SIGTERM to a worker (a terminal's Ctrl-C reaches all of them): the worker turns it into
  :class:`Interrupted` raised in its main thread, so the ``with ShardWriter`` block it is in deletes its temp
  file, and exits. Further signals are ignored while it cleans up. A shard that is complete when the signal
  comes is renamed into place and reported first (:func:`hold_stop`), so no whole shard goes unrecorded.
- The parent dies without a word (SIGKILL, OOM killer): ``PR_SET_PDEATHSIG`` (Linux) and, everywhere, a watchdog
  thread polling ``os.getppid()`` send the worker SIGTERM, which ends it as above.
- A worker dies or fails: the others are stopped and the parent raises the worker's error (or says how it died).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import pickle
import queue
import signal
import sys
import threading
import time
import traceback
from multiprocessing.connection import wait as wait_for
from typing import Any, Callable, Iterator, Sequence

log = logging.getLogger(__name__)

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
#: seconds between the parent's checks of its workers, and between a worker's checks of its parent
POLL_S = 0.2
#: seconds a worker gets to clean up after SIGTERM before it is killed
GRACE_S = 10.0


class Interrupted(KeyboardInterrupt):
    """Stopped by a signal (``signum``); a ``KeyboardInterrupt``, so code that handles Ctrl-C handles it."""

    def __init__(self, signum: int, message: str | None = None):
        self.signum = signum
        super().__init__(message or f"stopped by {signal.Signals(signum).name}")


class RemoteTraceback(Exception):
    """The traceback of an error raised in a worker process (the ``__cause__`` of the error re-raised)."""


class StopSignals:
    """While active (``with StopSignals() as stop``), SIGINT and SIGTERM stop the process cleanly.

    ``raise_now`` (default): the first signal raises :class:`Interrupted` in the main thread, so ``with`` blocks
    unwind (a shard writer deletes its temp file); later signals only set ``signum``, so the cleanup itself is not
    interrupted. With ``raise_now = False`` every signal only sets ``signum`` for a loop that polls it. Previous
    handlers are restored on exit; a signal the process ignores stays ignored. Outside the main thread (where
    Python cannot install handlers) it does nothing.
    """

    def __init__(self, raise_now: bool = True):
        self.raise_now = raise_now
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum, frame) -> None:
        first = self.signum is None
        self.signum = signum
        if first and self.raise_now:
            raise Interrupted(signum)

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        """A block a signal must not cut short (a finished shard being renamed into place and recorded): a
        signal that arrives meanwhile raises :class:`Interrupted` when the block ends."""
        raise_now, self.raise_now = self.raise_now, False
        try:
            yield
        finally:
            self.raise_now = raise_now
        if raise_now and self.signum is not None:
            raise Interrupted(self.signum)

    def __enter__(self) -> "StopSignals":
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                if signal.getsignal(sig) is not signal.SIG_IGN:
                    self._previous[sig] = signal.signal(sig, self._handle)
        _ACTIVE.append(self)
        return self

    def __exit__(self, *exc) -> None:
        _ACTIVE.remove(self)
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}


_ACTIVE: list[StopSignals] = []  # the StopSignals blocks this process is in, innermost last


def hold_stop():
    """:meth:`StopSignals.held` of the innermost active :class:`StopSignals` (nothing to hold without one)."""
    return _ACTIVE[-1].held() if _ACTIVE else contextlib.nullcontext()


def exit_code(exc: BaseException) -> int:
    """The shell's exit status for a process stopped by ``exc``: 128 + the signal (SIGINT: 130, SIGTERM: 143)."""
    return 128 + (exc.signum if isinstance(exc, Interrupted) else signal.SIGINT)


# -- worker side ---------------------------------------------------------------------------------------------------
def _watch_parent(parent_pid: int) -> None:
    """Make this process get SIGTERM when ``parent_pid`` dies: the kernel's parent-death signal where there is
    one, and a polling thread for the rest (and for the window before prctl took effect)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            PR_SET_PDEATHSIG = 1
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(POLL_S)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="ddpwm-parent-watchdog", daemon=True).start()


def _worker_main(fn: Callable, tasks, results, parent_pid: int) -> None:
    """A worker's loop: run ``fn(*args, progress=..., commit=...)`` for each ``(key, args)`` from ``tasks``
    until None."""
    stop = StopSignals().__enter__()  # for the process's lifetime: a worker stops only by exiting
    _watch_parent(parent_pid)
    pid = os.getpid()
    try:
        while True:
            task = tasks.get()
            if task is None:
                return
            key, args = task
            results.put(("start", key, pid))
            try:
                fn(*args, progress=lambda n: results.put(("tick", key, n)),
                   commit=lambda result: results.put(("done", key, result)))
            except Interrupted:
                raise
            except BaseException as e:  # noqa: BLE001 (reported to the parent, which re-raises it)
                tb = traceback.format_exc()
                try:
                    payload = pickle.dumps(e)
                except Exception:  # an exception that does not pickle: keep its text
                    payload = pickle.dumps(RuntimeError(f"{type(e).__name__}: {e}"))
                results.put(("error", key, (payload, tb)))
                return
    except Interrupted as e:
        if os.getppid() != parent_pid:  # nobody will read what is still queued: do not wait for it at exit
            results.cancel_join_thread()
        sys.exit(exit_code(e))
    finally:
        stop.raise_now = False  # a signal during the interpreter's exit must not interrupt its cleanup


# -- parent side ---------------------------------------------------------------------------------------------------
def run_tasks(
    fn: Callable,
    tasks: Sequence[tuple[Any, tuple]],
    workers: int,
    stop: StopSignals,
    on_done: Callable[[Any, Any], None],
    on_tick: Callable[[int], None] = lambda n: None,
    describe: Callable[[Any], str] = str,
) -> None:
    """Run ``fn(*args, progress=..., commit=...)`` for every ``(key, args)`` of ``tasks`` in ``workers`` spawn
    processes. ``fn`` must be importable (a module-level function); its ``progress(n)`` calls reach
    ``on_tick(n)``, and its one ``commit(result)`` call (made inside :func:`hold_stop` once its output is in
    place, so a stop cannot fall between the two) reaches ``on_done(key, result)`` in this process.

    Raises :class:`Interrupted` once ``stop`` has seen a signal (after the workers are stopped), a worker's own
    error (its traceback chained as :class:`RemoteTraceback`), or ``RuntimeError`` naming a worker that died.
    ``describe(key)`` names a task in messages.
    """
    ctx = mp.get_context("spawn")
    task_q, result_q = ctx.Queue(), ctx.Queue()
    for task in tasks:
        task_q.put(task)
    procs = [ctx.Process(target=_worker_main, args=(fn, task_q, result_q, os.getpid()), name=f"ddpwm-worker-{i}")
             for i in range(max(1, min(workers, len(tasks))))]
    for _ in procs:
        task_q.put(None)
    current: dict[int, Any] = {}  # worker pid -> key of the task it runs
    remaining = {key for key, _ in tasks}

    def handle(msg) -> None:
        kind, key, value = msg
        if kind == "start":
            current[value] = key
        elif kind == "tick":
            on_tick(value)
        elif kind == "done":
            remaining.discard(key)
            on_done(key, value)
        elif kind == "error":
            payload, tb = value
            raise pickle.loads(payload) from RemoteTraceback(f"in the worker writing {describe(key)}:\n{tb}")

    raise_now, stop.raise_now = stop.raise_now, False  # the loop below polls stop.signum
    try:
        for p in procs:
            p.start()
        while remaining and stop.signum is None:
            try:
                msg = result_q.get(timeout=POLL_S)
            except queue.Empty:
                if stop.signum is None:
                    _check_alive(procs, current, remaining, describe)
                continue
            handle(msg)
    finally:
        _stop_workers(procs, task_q, result_q, handle)
        stop.raise_now = raise_now
    if stop.signum is not None:
        raise Interrupted(stop.signum)


def _check_alive(procs, current, remaining, describe) -> None:
    for p in procs:
        if p.exitcode not in (None, 0):
            how = (f"killed by {signal.Signals(-p.exitcode).name}" if p.exitcode < 0 else f"exit status {p.exitcode}")
            task = current.get(p.pid)
            if p.exitcode - 128 in STOP_SIGNALS:  # a worker that was signalled on its own stops the run
                signum = signal.Signals(p.exitcode - 128)
                raise Interrupted(signum, f"worker process {p.pid} was stopped by {signum.name} while writing "
                                          f"{describe(task) if task is not None else 'nothing yet'}")
            raise RuntimeError(f"worker process {p.pid} died ({how}) while writing "
                               f"{describe(task) if task is not None else 'nothing yet'}: out of memory, or killed "
                               "from outside? The shards finished so far are kept; re-run to resume")
    if all(p.exitcode is not None for p in procs) and remaining:
        raise RuntimeError(f"every worker exited but {len(remaining)} task(s) never finished: "
                           f"{', '.join(describe(k) for k in sorted(remaining))}")


def _stop_workers(procs, task_q, result_q, handle) -> None:
    """Join finished workers; SIGTERM live ones, keep handing over their results until they exit (at most
    ``GRACE_S`` seconds), then SIGKILL the rest."""
    started = [p for p in procs if p.pid is not None]
    for p in started:
        if p.exitcode is None:
            with contextlib.suppress(OSError):
                os.kill(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + GRACE_S
    while any(p.exitcode is None for p in started) and time.monotonic() < deadline:
        _drain(result_q, handle)
        wait_for([p.sentinel for p in started if p.exitcode is None], POLL_S)
    for p in started:
        if p.exitcode is None:
            log.warning("worker process %d did not stop within %.0f s of SIGTERM; killing it", p.pid, GRACE_S)
            p.kill()
    for p in started:
        p.join(GRACE_S)
    _drain(result_q, handle)
    for q in (task_q, result_q):  # tasks never started may still be queued: do not wait at exit to send them
        q.close()
        q.cancel_join_thread()


def _drain(result_q, handle) -> None:
    """Hand over the results already queued (``done`` ones are finished shards worth keeping); errors of
    stopping workers are dropped, the reason for stopping is already being raised."""
    while True:
        try:
            msg = result_q.get_nowait()
        except (queue.Empty, OSError, EOFError, ValueError):
            return
        if msg[0] in ("done", "tick", "start"):
            try:
                handle(msg)
            except Exception:  # noqa: BLE001 (keep stopping the workers; the log says what failed)
                log.exception("handling the result of a stopping worker failed")
