"""The server's one match thread: POST /v1/match bodies in, answers (or errors) out.

Each round takes every request waiting (up to `max_batch`), parses and checks each,
embeds them together (one encoder call per character: a batch of 16 costs about four
single calls) and then searches them together (Engine.answer_many). The event loop keeps
reading requests meanwhile; under load the rounds grow and the per-request cost falls.

- A round waits a little for the rest of a burst: the clients of the last round got
  their answers together and come back together. While fewer than the last round's count
  are in, it sleeps COALESCE_GAP_S at a time as long as more keep arriving, up to
  COALESCE_MAX_S. Measured at 16 connections: rounds of 16 instead of 8, each request
  0.83 times the cost, 1.2-1.4 times the throughput (alternating runs).
- A request that reaches the endpoint alone (no other in the same turn of the event
  loop) while the thread is idle is answered in the event loop itself: handing it to the
  thread and back costs two thread wake-ups (one-connection p50 1.27 against 1.38 ms,
  alternating runs).
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
from collections.abc import Callable

log = logging.getLogger("phasematch.server")

_STOP = object()
COALESCE_GAP_S = 0.0002  # a round's wait for more of its burst, one sleep at a time
COALESCE_MAX_S = 0.002  # and in all


class MatchQueue:
    def __init__(self, parse: Callable, answer_batch: Callable, max_batch: int = 32,
                 setup: Callable[[], None] | None = None):
        """parse(kind, body) -> a prepared request (raises to refuse it);
        answer_batch(list of prepared) -> list of answers or exceptions, in order;
        setup(): run first in each thread that matches (per-thread library settings)."""
        self._parse, self._answer_batch, self._setup = parse, answer_batch, setup
        self.max_batch = int(max_batch)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._arrived: list = []  # this turn of the event loop's requests (see _dispatch)
        self._queued = 0  # requests handed to the thread and not yet answered
        self._lock = threading.Lock()
        self._loop_setup = False
        self._last_round = 1  # requests in the thread's last round
        self._thread = threading.Thread(target=self._serve, name="phasematch-match", daemon=True)
        self._thread.start()

    async def submit(self, kind: str, body: bytes) -> dict:
        """The answer to one body; raises what parsing or matching raised."""
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        if not self._arrived:  # after the requests that arrived in this turn have run
            loop.call_soon(self._dispatch)
        self._arrived.append((loop, future, kind, body))
        return await future

    def _dispatch(self) -> None:
        """This turn's requests: a lone one with the thread idle answered here, the rest
        queued for the thread."""
        arrived, self._arrived = self._arrived, []
        with self._lock:
            inline = len(arrived) == 1 and self._queued == 0
            if not inline:
                self._queued += len(arrived)
        if not inline:  # (one item per turn: the thread takes a turn's requests together)
            self._queue.put(arrived)
            return
        if not self._loop_setup and self._setup is not None:
            self._setup()  # the event loop's thread matches too
        self._loop_setup = True
        (_, future, _, _), = arrived
        _settle([(future, self._outcomes(arrived)[0])])

    def close(self) -> None:
        self._queue.put(_STOP)
        self._thread.join(timeout=10)

    def _serve(self) -> None:
        if self._setup is not None:
            self._setup()
        pending: list = []  # requests taken from the queue and not yet in a round
        while True:
            if not pending:
                item = self._queue.get()
                if item is _STOP:
                    return
                pending = list(item)
            stop, slept = False, False
            deadline = time.perf_counter() + COALESCE_MAX_S
            while len(pending) < self.max_batch:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    # the last round's clients come back together: while they keep coming
                    # (one gap at a time, up to the deadline), wait for the rest of them
                    if (slept or len(pending) >= self._last_round
                            or time.perf_counter() + COALESCE_GAP_S > deadline):
                        break
                    time.sleep(COALESCE_GAP_S)
                    slept = True
                    continue
                if item is _STOP:
                    stop = True
                    break
                pending.extend(item)
                slept = False
            batch, pending = pending[: self.max_batch], pending[self.max_batch :]
            self._last_round = len(batch)
            outcomes = self._outcomes(batch)
            with self._lock:  # before the answers go out: their clients' next requests
                self._queued -= len(batch)  # may come back alone
            self._deliver(batch, outcomes)
            if stop:
                return

    def _outcomes(self, batch: list) -> list:
        """The answer or exception of each request of a round."""
        try:
            outcomes: list = [None] * len(batch)
            ready, where = [], []
            for i, (_, _, kind, body) in enumerate(batch):
                try:
                    ready.append(self._parse(kind, body))
                    where.append(i)
                except Exception as exc:  # noqa: BLE001 (a refused request: its answer)
                    outcomes[i] = exc
            if ready:
                answers = self._answer_batch(ready)
                if len(answers) != len(ready):
                    raise RuntimeError(f"{len(answers)} answers to {len(ready)} requests")
                for i, outcome in zip(where, answers):
                    outcomes[i] = outcome
            return outcomes
        except Exception as exc:  # a bug: every request of the round gets it (a 500)
            log.exception("match round failed")
            return [exc] * len(batch)

    @staticmethod
    def _deliver(batch: list, outcomes: list) -> None:
        by_loop: dict = {}
        for (loop, future, _, _), outcome in zip(batch, outcomes):
            by_loop.setdefault(loop, []).append((future, outcome))
        for loop, pairs in by_loop.items():  # one wake-up of the event loop per round
            try:
                loop.call_soon_threadsafe(_settle, pairs)
            except RuntimeError:  # the loop has closed: nobody is waiting any more
                pass


def _settle(pairs: list) -> None:
    for future, outcome in pairs:
        if future.done():  # the client went away and the request was cancelled
            continue
        if isinstance(outcome, BaseException):
            future.set_exception(outcome)
        else:
            future.set_result(outcome)
