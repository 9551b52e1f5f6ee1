"""The one worker pool of collection, evaluation and closed-loop rollouts: spawned processes,
one game each, with progress, retries and a clean shutdown.

    failed = run_tasks(play, tasks, labels, workers=2, initializer=init, initargs=(settings,),
                       on_result=lambda task, result: ..., on_error=print)

* Workers are spawned (a fresh interpreter: the game cannot run in a forked child) and die with
  the main process, even on kill -9 (no orphan writes into a store).
* A task that raises is retried, up to `max_attempts` in all; a game process that dies (the
  pool breaks) is restarted and its tasks redone. `FatalTaskError` aborts at once: the pool's
  workers are stopped and the error is raised as one line in the main process.
* `fresh_process=True` runs every task in a new process (one game per task).
* A worker reports progress with `report(steps)`; the main process shows steps per second.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import queue
import signal
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from jaxkart import determinism

MAX_ATTEMPTS = 3  # per task, counting game crashes


class FatalTaskError(RuntimeError):
    """A worker's error that a retry cannot fix (a bad track, checkpoint or set-up)."""


_QUEUE = None


def report(steps: int) -> None:
    """Worker side: `steps` more game steps done (shown as a rate by the main process)."""
    if _QUEUE is not None:
        _QUEUE.put(int(steps))


def _init(progress_queue, initializer, initargs) -> None:
    global _QUEUE
    set_parent_death_signal()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the main process handles Ctrl-C
    _QUEUE = progress_queue
    if initializer is not None:
        initializer(*initargs)


def set_parent_death_signal() -> None:
    """This process dies with its parent (kill -9 included)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _drain(progress) -> int:
    total = 0
    while True:
        try:
            total += progress.get_nowait()
        except (queue.Empty, OSError, ValueError):
            return total


def _stop(pool: ProcessPoolExecutor) -> None:
    """Stops a pool now: cancels what has not started and ends the running workers."""
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        try:
            process.terminate()
        except Exception:  # noqa: BLE001 (already gone)
            pass
    try:
        pool.shutdown(wait=True, cancel_futures=True)
    except Exception:  # noqa: BLE001 (a broken pool: nothing left to wait for)
        pass


def run_tasks(fn, tasks: list, labels: list[str], *, workers: int, initializer=None,
              initargs: tuple = (), fresh_process: bool = False, on_result=None,
              on_error=None, bar=None, max_attempts: int = MAX_ATTEMPTS) -> list[str]:
    """Runs `fn(task)` for every task in worker processes; returns the labels of the tasks that
    failed `max_attempts` times. `on_result(task, result)` runs in the main process for each
    finished task, `on_error(line)` for each retried failure; `bar`, a tqdm bar, is advanced per
    task and shows the steps per second that workers `report`."""
    # Workers run a policy single-threaded next to their game, at the pinned instruction set
    # (spawned children read XLA_FLAGS when they start JAX).
    os.environ["XLA_FLAGS"] = determinism.with_policy_xla_flags(os.environ.get("XLA_FLAGS"))
    context = mp.get_context("spawn")
    progress = context.Queue()
    attempts = [0] * len(tasks)
    pending = list(range(len(tasks)))
    failed, steps, start = [], 0, time.monotonic()
    say = on_error or (lambda line: None)
    try:
        while pending:
            pool = ProcessPoolExecutor(max(1, min(workers, len(pending))), mp_context=context,
                                       initializer=_init,
                                       initargs=(progress, initializer, initargs),
                                       max_tasks_per_child=1 if fresh_process else None)
            futures = {}
            for i in pending:
                attempts[i] += 1
                futures[pool.submit(fn, tasks[i])] = i
            pending = []
            try:
                while futures:
                    done, _ = wait(futures, timeout=0.5, return_when=FIRST_COMPLETED)
                    steps += _drain(progress)
                    if bar is not None:
                        rate = steps / max(time.monotonic() - start, 1e-9)
                        bar.set_postfix_str(f"{rate:.0f} steps/s")
                    broken = False
                    for future in done:
                        i = futures.pop(future)
                        try:
                            result = future.result()
                        except FatalTaskError:
                            _stop(pool)
                            raise
                        except BrokenProcessPool:
                            broken = True
                            pending.append(i)
                            continue
                        except Exception as e:  # noqa: BLE001 (a game error: retry the task)
                            say(f"  {labels[i]} failed: {type(e).__name__}: {e}")
                            pending.append(i)
                            continue
                        if bar is not None:
                            bar.update(1)
                        if on_result is not None:
                            on_result(tasks[i], result)
                    if broken:
                        pending.extend(futures.values())
                        futures = {}
                        say("  a game process died; restarting workers and redoing its tasks")
            except BaseException:
                _stop(pool)
                raise
            else:
                pool.shutdown(wait=True)
            for i in list(pending):
                if attempts[i] >= max_attempts:
                    pending.remove(i)
                    failed.append(labels[i])
    finally:
        _drain(progress)
        progress.close()
        progress.join_thread()
    return failed
