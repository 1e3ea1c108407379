"""Where the actors of a run with workers live: processes on this machine, or Ray actors.

Both pools give the learner (:mod:`training.distributed`) the same calls:

* ``start(version, flat)`` -- start every actor with the learner's weights;
* ``publish(version, flat)`` -- newer weights, picked up by each actor before its next chunk;
* ``assign(worker, ticket)`` -- one more episode for that actor;
* ``receive(timeout_s)`` -- the chunks (and failures) that arrived, waiting at most
  ``timeout_s`` for the first; the learner stops calling it while it is behind, and the actors
  then wait (the bound below), which is how the learner holds its replay ratio;
* ``dead_workers()`` and ``restart(worker)`` -- an actor that died (killed, out of memory) is
  started again from the current weights; the learner hands its unfinished tickets out again;
* ``close()``.

Bounds: a process actor has its own ticket queue and its own chunk queue of
``queue_chunks_per_worker`` chunks (one queue per actor, so an actor killed while writing
corrupts nobody else's); a Ray actor has at most ``queue_chunks_per_worker`` chunk requests in
flight.  Multiprocessing uses ``spawn``: torch and pybullet are not fork-safe once initialised.
"""

from __future__ import annotations

import logging
import multiprocessing
import queue
import time
from collections import defaultdict
from typing import Any, Protocol

import numpy as np

from runtime.contract import Contract
from training.actors import ActorFailure, EpisodeTicket, RayActorShell, SharedWeights, TransitionChunk, run_actor_process
from training.config import TrainConfig

__all__ = ["ActorPool", "ProcessActorPool", "RayActorPool"]

log = logging.getLogger(__name__)

#: how long close() waits for the actor processes to end by themselves before terminating them
#: (an actor holds nothing worth saving; one still starting up would otherwise delay the end)
_STOP_GRACE_S = 1.0
#: how long to wait for a process that was told to end (terminated, or restarted after dying)
_JOIN_S = 5.0


class ActorPool(Protocol):
    workers: int

    def start(self, version: int, flat: np.ndarray) -> None: ...
    def publish(self, version: int, flat: np.ndarray) -> None: ...
    def assign(self, worker: int, ticket: EpisodeTicket) -> None: ...
    def receive(self, timeout_s: float) -> list[TransitionChunk | ActorFailure]: ...
    def dead_workers(self) -> list[int]: ...
    def restart(self, worker: int) -> None: ...
    def close(self) -> None: ...


class ProcessActorPool:
    """Actor processes (``multiprocessing``, spawn) numbered 1..workers."""

    def __init__(self, config: TrainConfig, contract: Contract, *, workers: int, chunk_env_steps: int,
                 queue_chunks_per_worker: int, tickets_per_worker: int, weights_size: int) -> None:
        self.workers = int(workers)
        self._args = (config, contract, int(chunk_env_steps))
        self._queue_chunks = int(queue_chunks_per_worker)
        self._queue_tickets = int(tickets_per_worker)
        self._context = multiprocessing.get_context("spawn")
        self._weights = SharedWeights(self._context, weights_size)
        self._stop = self._context.Event()
        self._processes: dict[int, Any] = {}
        self._tickets: dict[int, Any] = {}
        self._chunks: dict[int, Any] = {}
        self._next_read = 0  # round-robin over the chunk queues, so no actor starves

    def start(self, version: int, flat: np.ndarray) -> None:
        self._weights.publish(version, flat)
        for worker in range(1, self.workers + 1):
            self._spawn(worker)

    def _spawn(self, worker: int) -> None:
        self._tickets[worker] = self._context.Queue(maxsize=self._queue_tickets)
        self._chunks[worker] = self._context.Queue(maxsize=self._queue_chunks)
        process = self._context.Process(
            target=run_actor_process, name=f"swarm-actor-{worker}", daemon=True,
            args=(worker, *self._args, self._tickets[worker], self._chunks[worker], self._weights, self._stop),
        )
        process.start()
        self._processes[worker] = process

    def publish(self, version: int, flat: np.ndarray) -> None:
        self._weights.publish(version, flat)

    def assign(self, worker: int, ticket: EpisodeTicket) -> None:
        # the learner never hands an actor more tickets than its queue holds
        self._tickets[worker].put_nowait(ticket)

    def receive(self, timeout_s: float) -> list[TransitionChunk | ActorFailure]:
        deadline = time.monotonic() + timeout_s
        while True:
            items = self._drain()
            if items or time.monotonic() >= deadline:
                return items
            time.sleep(0.0005)

    def _drain(self) -> list[TransitionChunk | ActorFailure]:
        items: list[TransitionChunk | ActorFailure] = []
        workers = sorted(self._chunks)
        for k in range(len(workers)):
            worker = workers[(self._next_read + k) % len(workers)]
            for _ in range(self._queue_chunks):
                try:
                    items.append(self._chunks[worker].get_nowait())
                except queue.Empty:
                    break
        self._next_read += 1
        return items

    def dead_workers(self) -> list[int]:
        return [worker for worker, process in self._processes.items() if process.exitcode is not None]

    def restart(self, worker: int) -> None:
        old = self._processes.pop(worker)
        log.warning("worker %d ended (exit code %s); starting it again from the learner's weights", worker, old.exitcode)
        old.join(timeout=_JOIN_S)
        for q in (self._tickets.pop(worker), self._chunks.pop(worker)):
            q.cancel_join_thread()
            q.close()
        self._spawn(worker)

    def close(self) -> None:
        self._stop.set()
        for worker, tickets in self._tickets.items():
            try:
                tickets.put_nowait(None)
            except queue.Full:
                pass  # the stop event ends it too
        deadline = time.monotonic() + _STOP_GRACE_S
        for process in self._processes.values():
            process.join(timeout=max(0.0, deadline - time.monotonic()))
            if process.is_alive():
                process.terminate()
                process.join(timeout=_JOIN_S)
        for q in (*self._tickets.values(), *self._chunks.values()):
            q.cancel_join_thread()
            q.close()
        self._processes.clear()


class RayActorPool:
    """Ray actors (:class:`~training.actors.RayActorShell`) numbered 1..workers.

    The learner asks each actor for one chunk at a time and keeps at most
    ``queue_chunks_per_worker`` requests in flight per actor, only while it has an unfinished
    ticket; newer weights travel with the next request (``ray.put`` once, shared by all).
    """

    def __init__(self, ray: Any, config: TrainConfig, contract: Contract, *, workers: int, chunk_env_steps: int,
                 queue_chunks_per_worker: int, cpus_per_worker: float) -> None:
        self.workers = int(workers)
        self._ray = ray
        self._args = (config, contract)
        self._chunk_env_steps = int(chunk_env_steps)
        self._in_flight_max = int(queue_chunks_per_worker)
        self._remote = ray.remote(num_cpus=cpus_per_worker, max_restarts=0)(RayActorShell)
        self._handles: dict[int, Any] = {}
        self._requests: dict[Any, int] = {}  # chunk request -> worker
        self._unfinished: dict[int, int] = defaultdict(int)  # tickets assigned and not ended
        self._sent_version: dict[int, int] = {}
        self._weights: tuple[int, Any] = (-1, None)
        self._dead: set[int] = set()

    def start(self, version: int, flat: np.ndarray) -> None:
        self.publish(version, flat)
        for worker in range(1, self.workers + 1):
            self._spawn(worker)

    def _spawn(self, worker: int) -> None:
        self._handles[worker] = self._remote.remote(*self._args, worker, self._chunk_env_steps)
        self._unfinished[worker] = 0
        self._sent_version[worker] = -1

    def publish(self, version: int, flat: np.ndarray) -> None:
        self._weights = (int(version), self._ray.put(np.asarray(flat, dtype=np.float32)))

    def assign(self, worker: int, ticket: EpisodeTicket) -> None:
        self._handles[worker].assign.remote(ticket)  # runs before the worker's later requests
        self._unfinished[worker] += 1

    def _top_up(self) -> None:
        in_flight: dict[int, int] = defaultdict(int)
        for worker in self._requests.values():
            in_flight[worker] += 1
        version, flat_ref = self._weights
        for worker, handle in self._handles.items():
            while worker not in self._dead and self._unfinished[worker] > 0 and in_flight[worker] < self._in_flight_max:
                newer = self._sent_version[worker] < version
                request = handle.play.remote(version if newer else None, flat_ref if newer else None)
                self._sent_version[worker] = version
                self._requests[request] = worker
                in_flight[worker] += 1

    def receive(self, timeout_s: float) -> list[TransitionChunk | ActorFailure]:
        ray = self._ray
        self._top_up()
        if not self._requests:
            time.sleep(timeout_s)
            return []
        ready, _ = ray.wait(list(self._requests), num_returns=1, timeout=timeout_s)
        if ready:
            ready, _ = ray.wait(list(self._requests), num_returns=len(self._requests), timeout=0)
        items: list[TransitionChunk | ActorFailure] = []
        for request in ready:
            worker = self._requests.pop(request)
            try:
                chunk = ray.get(request)
            except ray.exceptions.RayActorError:
                self._dead.add(worker)
                continue
            except ray.exceptions.RayTaskError as exc:
                items.append(ActorFailure.of(worker, exc.cause if isinstance(exc.cause, BaseException) else exc))
                continue
            if chunk is None:
                continue
            if chunk.outcome is not None:
                self._unfinished[worker] -= 1
            items.append(chunk)
        return items

    def dead_workers(self) -> list[int]:
        return sorted(self._dead)

    def restart(self, worker: int) -> None:
        log.warning("Ray worker %d died; starting it again from the learner's weights", worker)
        self._dead.discard(worker)
        for request in [r for r, w in self._requests.items() if w == worker]:
            del self._requests[request]
        try:
            self._ray.kill(self._handles[worker], no_restart=True)
        except Exception:  # already gone
            pass
        self._spawn(worker)

    def close(self) -> None:
        for handle in self._handles.values():
            try:
                self._ray.kill(handle, no_restart=True)
            except Exception:  # already gone
                pass
        self._handles.clear()
        self._requests.clear()
