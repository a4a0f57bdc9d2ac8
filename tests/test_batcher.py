"""The batching queue, tested the way Ray Serve tests its batching: block the batch function on
an event, act on the queue meanwhile, then release it and look at what each batch saw."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from app.inference import forming
from app.inference.batcher import Batcher
from app.inference.queue_contract import Draining, Expired, QueueFull
from app.inference.worker import Worker


class Recorder:
    """A batch function that records every batch and can be held on an event."""

    def __init__(self, fn: Callable[[int], int] = lambda x: 2 * x) -> None:
        self.batches: list[list[int]] = []
        self.gate = threading.Event()
        self.gate.set()
        self.entered = threading.Event()
        self.fn = fn

    def hold(self) -> None:
        self.gate.clear()

    def release(self) -> None:
        self.gate.set()

    def __call__(self, items: list[int]) -> list[int]:
        self.batches.append(list(items))
        self.entered.set()
        self.gate.wait(10)
        return [self.fn(x) for x in items]


async def until(cond: Callable[[], bool], timeout: float = 5.0) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not cond():
        if loop.time() > end:
            raise AssertionError("condition not reached")
        await asyncio.sleep(0.002)


def run(coro) -> None:  # type: ignore[no-untyped-def]
    asyncio.run(coro)


def test_results_come_back_in_order_and_batches_form_from_what_waits() -> None:
    async def main() -> None:
        rec = Recorder()
        b: Batcher[int, int] = Batcher(rec, max_batch_size=8)
        await b.start()
        rec.hold()
        first = asyncio.ensure_future(b(0))
        await until(lambda: len(rec.batches) == 1)
        rest = [asyncio.ensure_future(b(i)) for i in range(1, 6)]
        await asyncio.sleep(0.01)
        rec.release()
        assert await first == 0
        assert [await f for f in rest] == [2, 4, 6, 8, 10]
        # the lone first request went in at once; the five that waited formed one batch
        assert rec.batches == [[0], [1, 2, 3, 4, 5]]
        await b.stop()

    run(main())


def test_a_cancelled_caller_never_reaches_the_batch() -> None:
    async def main() -> None:
        rec = Recorder()
        b: Batcher[int, int] = Batcher(rec, max_batch_size=8)
        await b.start()
        rec.hold()
        first = asyncio.ensure_future(b(1))
        await until(lambda: len(rec.batches) == 1)
        gone = asyncio.ensure_future(b(2))
        kept = asyncio.ensure_future(b(3))
        await asyncio.sleep(0)
        gone.cancel()
        rec.release()
        assert await first == 2 and await kept == 6
        assert rec.batches == [[1], [3]]
        with pytest.raises(asyncio.CancelledError):
            await gone
        await b.stop()

    run(main())


def test_queue_full_is_refused_at_once() -> None:
    async def main() -> None:
        rec = Recorder()
        b: Batcher[int, int] = Batcher(rec, max_batch_size=4, max_queue=2)
        await b.start()
        rec.hold()
        running = asyncio.ensure_future(b(0))
        await until(lambda: len(rec.batches) == 1)
        queued = [b.submit(1), b.submit(2)]
        with pytest.raises(QueueFull):
            b.submit(3)
        assert b.queued_units == 2
        rec.release()
        assert [await f for f in queued] == [2, 4] and await running == 0
        b.submit(4)  # room again
        await b.stop()

    run(main())


def test_units_bound_the_queue_and_the_batch() -> None:
    async def main() -> None:
        seen: list[list[list[int]]] = []

        def fn(items: list[list[int]]) -> list[int]:
            seen.append(items)
            return [len(x) for x in items]

        b: Batcher[list[int], int] = Batcher(fn, max_batch_size=4, max_queue=6, size_of=len)
        await b.start()
        futures = [b.submit([1, 2]), b.submit([3, 4, 5]), b.submit([6])]
        with pytest.raises(QueueFull):
            b.submit([7])  # 2 + 3 + 1 + 1 > 6 units
        assert [await f for f in futures] == [2, 3, 1]
        assert all(sum(len(x) for x in batch) <= 4 for batch in seen)
        big = await b([1, 2, 3, 4, 5])  # bigger than a batch: runs alone
        assert big == 5
        await b.stop()

    run(main())


def test_a_request_past_its_deadline_is_answered_504_and_never_run() -> None:
    async def main() -> None:
        rec = Recorder()
        b: Batcher[int, int] = Batcher(rec, max_batch_size=8)
        await b.start()
        rec.hold()
        first = asyncio.ensure_future(b(1))
        await until(lambda: len(rec.batches) == 1)
        late = b.submit(2, deadline=time.monotonic() + 0.02)
        ok = b.submit(3, deadline=time.monotonic() + 30)
        await asyncio.sleep(0.05)
        rec.release()
        assert await first == 2 and await ok == 6
        with pytest.raises(Expired):
            await late
        assert rec.batches == [[1], [3]]
        await b.stop()

    run(main())


def test_an_exception_fails_its_own_batch_only() -> None:
    async def main() -> None:
        def fn(items: list[int]) -> list[int]:
            if 13 in items:
                raise ValueError("unlucky batch")
            return items

        b: Batcher[int, int] = Batcher(fn, max_batch_size=2)
        await b.start()
        bad = [b.submit(13), b.submit(1)]
        good = [b.submit(2), b.submit(3)]
        for f in bad:
            with pytest.raises(ValueError, match="unlucky"):
                await f
        assert [await f for f in good] == [2, 3]
        await b.stop()

    run(main())


def test_a_wrong_number_of_results_fails_the_batch() -> None:
    async def main() -> None:
        b: Batcher[int, int] = Batcher(lambda items: items[:-1], max_batch_size=4)
        await b.start()
        with pytest.raises(RuntimeError, match="results"):
            await b(1)
        assert b.failures_in_row == 1  # a failure for readiness too
        await b.stop()

    run(main())


async def one_a_turn(b: Batcher[int, int], values: list[int]) -> list[asyncio.Future[int]]:
    """Submit ``values`` one an event loop turn, as grpc.aio hands the loop one call a turn."""
    out = []
    for v in values:
        await asyncio.sleep(0)
        out.append(b.submit(v))
    return out


def test_under_load_a_batch_takes_what_keeps_arriving_and_no_more() -> None:
    """Idle, a lone request runs at once. Under load (requests arrived while a batch ran), the
    next batch gives the loop turns while requests keep arriving, one a turn, and takes them;
    one that comes after the arrivals stopped is not waited for (it was, up to max_wait_ms,
    before: a wait for requests that were not coming)."""

    async def main() -> None:
        rec = Recorder()
        b: Batcher[int, int] = Batcher(rec, max_batch_size=8, max_wait_ms=300)
        await b.start()
        alone = asyncio.ensure_future(b(1))
        await until(lambda: len(rec.batches) == 1)
        assert await alone == 2
        rec.hold()
        running = asyncio.ensure_future(b(2))
        await until(lambda: len(rec.batches) == 2)
        queued = b.submit(3)  # arrives while a batch runs: under load
        rec.release()
        trickled = await one_a_turn(b, [4, 5])
        assert [await f for f in [running, queued, *trickled]] == [4, 6, 8, 10]
        await asyncio.sleep(0.05)  # the arrivals have stopped
        assert await b(6) == 12
        assert rec.batches == [[1], [2], [3, 4, 5], [6]]
        await b.stop()

    run(main())


def test_under_load_each_turn_of_the_wait_lets_a_transports_thread_hand_in_the_next(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """grpc.aio's poller thread hands the event loop one call at a time, and on a core shared
    with the loop it runs only when the loop's thread yields the core. Modelled exactly: a
    thread that hands in its next request only when a turn of the batch's wait yields. Under
    load the batch takes all three it hands in; a wait that spun its turns without yielding
    would run the batch with the one request that had come."""
    yielded, handed = threading.Semaphore(0), threading.Semaphore(0)

    def yield_core() -> None:  # the core to the other thread, back once it has run
        yielded.release()
        assert handed.acquire(timeout=5)

    monkeypatch.setattr(forming, "_yield_core", yield_core)

    async def main() -> None:
        rec = Recorder()
        b: Batcher[int, int] = Batcher(rec, max_batch_size=8, max_wait_ms=5000)
        await b.start()
        loop = asyncio.get_running_loop()
        rec.hold()
        running = asyncio.ensure_future(b(0))
        await until(lambda: len(rec.batches) == 1)
        queued = b.submit(1)  # arrives while a batch runs: under load
        handed_in: list[asyncio.Future[int]] = []
        stop = threading.Event()

        def poller() -> None:
            pending = [2, 3, 4]
            while not stop.is_set():
                if not yielded.acquire(timeout=0.05):
                    continue
                if pending:
                    v = pending.pop(0)
                    loop.call_soon_threadsafe(lambda v=v: handed_in.append(b.submit(v)))
                handed.release()

        thread = threading.Thread(target=poller)
        thread.start()
        try:
            rec.release()
            assert [await running, await queued] == [0, 2]
            await until(lambda: len(handed_in) == 3)
            assert [await f for f in handed_in] == [4, 6, 8]
        finally:
            stop.set()
            thread.join()
        assert rec.batches == [[0], [1, 2, 3, 4]]
        await b.stop()

    run(main())


def test_a_batch_waits_for_arrivals_at_most_max_batch_size_and_max_wait_ms() -> None:
    async def main() -> None:
        rec = Recorder()
        b: Batcher[int, int] = Batcher(rec, max_batch_size=4, max_wait_ms=300)
        await b.start()
        rec.hold()
        first = asyncio.ensure_future(b(0))
        await until(lambda: len(rec.batches) == 1)
        b.submit(1)
        rec.release()
        futures = await one_a_turn(b, list(range(2, 12)))  # arrivals that do not stop
        await asyncio.gather(first, *futures)
        assert max(len(batch) for batch in rec.batches) == 4
        assert sorted(x for batch in rec.batches for x in batch) == list(range(12))
        # no arrivals after the first: a batch under load waits a few loop turns, not 300 ms
        rec.hold()
        running = asyncio.ensure_future(b(20))
        await until(lambda: len(rec.batches) >= 5 and rec.batches[-1] == [20])
        lone = b.submit(21)
        started = time.monotonic()
        rec.release()
        await asyncio.gather(running, lone)
        assert time.monotonic() - started < 0.1 and rec.batches[-1] == [21]
        await b.stop()

    run(main())


def test_drain_finishes_queued_work_and_refuses_new_work() -> None:
    async def main() -> None:
        rec = Recorder()
        b: Batcher[int, int] = Batcher(rec, max_batch_size=2)
        await b.start()
        rec.hold()
        futures = [b.submit(i) for i in range(5)]
        await until(lambda: len(rec.batches) == 1)
        stopping = asyncio.ensure_future(b.stop(drain_s=5))
        await asyncio.sleep(0.01)
        with pytest.raises(Draining):
            b.submit(99)
        assert not b.running
        rec.release()
        await stopping
        assert [await f for f in futures] == [0, 2, 4, 6, 8]

    run(main())


def test_drain_that_runs_out_of_time_answers_the_rest() -> None:
    async def main() -> None:
        rec = Recorder()
        b: Batcher[int, int] = Batcher(rec, max_batch_size=1)
        await b.start()
        rec.hold()
        futures = [b.submit(i) for i in range(3)]
        await until(lambda: len(rec.batches) == 1)
        await b.stop(drain_s=0.05)
        for f in futures:  # the running one and the queued ones: one answer each
            assert f.done()
            with pytest.raises(Draining):
                f.result()
        rec.release()

    run(main())


def test_submit_before_start_is_refused() -> None:
    async def main() -> None:
        b: Batcher[int, int] = Batcher(lambda items: items)
        with pytest.raises(Draining, match="not started"):
            b.submit(1)
        with pytest.raises(ValueError):
            Batcher(lambda items: items, max_batch_size=0)

    run(main())


def test_a_client_that_disconnects_is_withdrawn_before_inference() -> None:
    """Predictor.score with a `gone` signal: the request leaves the queue unrun."""
    from app.errors import ClientGone
    from app.inference.predictor import Predictor
    from app.observation import Observation

    async def main() -> None:
        rec = Recorder(fn=lambda _job: ([], 0.0))  # type: ignore[arg-type,return-value]
        predictor = Predictor.__new__(Predictor)  # no models needed: score() uses its queues
        predictor.queues = {"m": Batcher(rec, max_batch_size=8)}  # type: ignore[dict-item]
        await predictor.queues["m"].start()
        rec.hold()
        scene = Observation(10, 10, [], np.zeros((0, 2)), [object()])  # type: ignore[list-item]
        first = asyncio.ensure_future(predictor.score("m", scene, time.monotonic() + 10))
        await until(lambda: len(rec.batches) == 1)
        gone = asyncio.Event()
        second = asyncio.ensure_future(
            predictor.score("m", scene, time.monotonic() + 10, gone=gone.wait)
        )
        await asyncio.sleep(0.01)
        gone.set()
        with pytest.raises(ClientGone):
            await second
        rec.release()
        await first
        assert len(rec.batches) == 1  # the withdrawn request never ran
        await predictor.queues["m"].stop()

    run(main())


# ----------------------------------------------------------------------------- the worker thread


def test_worker_runs_jobs_in_order_on_its_own_thread() -> None:
    async def main() -> None:
        w = Worker("test-worker")
        seen: list[tuple[int, str]] = []

        def job(i: int) -> int:
            seen.append((i, threading.current_thread().name))
            return i * i

        assert await asyncio.gather(*(w.run(job, i) for i in range(5))) == [0, 1, 4, 9, 16]
        assert seen == [(i, "test-worker") for i in range(5)]
        with pytest.raises(ZeroDivisionError):  # an exception goes to its own caller
            await w.run(lambda: 1 / 0)
        assert await w.run(job, 7) == 49  # and the thread goes on
        w.close()
        with pytest.raises(RuntimeError, match="closed"):
            w.run(job, 1)

    run(main())


def test_worker_skips_a_cancelled_job_and_drops_a_late_result() -> None:
    async def main() -> None:
        w = Worker("test-worker")
        gate, entered, ran = threading.Event(), threading.Event(), []

        def blocked() -> str:
            entered.set()
            gate.wait(10)
            ran.append("blocked")
            return "late"

        first = w.run(blocked)
        second = w.run(lambda: ran.append("second"))
        await until(entered.is_set)
        second.cancel()  # before it started
        first.cancel()  # while it runs: its result has nobody to go to
        gate.set()
        assert await w.run(lambda: "after") == "after"
        assert ran == ["blocked"] and first.cancelled()
        w.close()

    run(main())


def test_worker_then_runs_on_the_loop_before_the_awaiter_and_cannot_strand_it() -> None:
    async def main() -> None:
        w = Worker("test-worker")
        order: list[str] = []
        loop_thread = threading.current_thread().name

        def then(outcome: object, ok: bool) -> None:
            order.append(f"then {outcome} {ok} {threading.current_thread().name == loop_thread}")

        async def awaiter() -> None:
            assert await w.run(lambda: 3, then=then) == 3
            order.append("awaiter")

        await awaiter()
        assert order == ["then 3 True True", "awaiter"]

        def broken(outcome: object, ok: bool) -> None:
            raise ValueError("then failed")

        # a failing then is the loop's to log; the future is settled all the same
        loop = asyncio.get_running_loop()
        loop.set_exception_handler(lambda _loop, _ctx: order.append("logged"))
        assert await asyncio.wait_for(w.run(lambda: 4, then=broken), 5) == 4
        assert order[-1] == "logged"
        w.close()

    run(main())


def test_callers_get_their_results_before_the_batcher_goes_on() -> None:
    """The results are set in the worker's callback: a caller answers a loop step before the
    batcher task records the batch (its metrics) and takes the next one."""
    order: list[str] = []

    class Recorder:
        def queue_depth(self, units: int) -> None:
            pass

        def batch(
            self, size: int, units: int, waits_s: object, run_s: float, origins: object = ()
        ) -> None:
            order.append("batch recorded")

        def dropped(self, reason: str, count: int) -> None:
            pass

    async def main() -> None:
        b: Batcher[int, int] = Batcher(lambda xs: [x + 1 for x in xs], observer=Recorder())
        await b.start()

        async def caller() -> None:
            assert await b(1) == 2
            order.append("caller answered")

        await caller()
        await until(lambda: len(order) == 2)
        assert order == ["caller answered", "batch recorded"]
        # a batch function giving too few results still fails its callers, and only them
        bad: Batcher[int, int] = Batcher(lambda xs: [])
        await bad.start()
        with pytest.raises(RuntimeError, match="0 results for 1"):
            await bad(1)
        await bad.stop()
        assert await b(5) == 6
        await b.stop()

    run(main())


def test_a_request_whose_batch_runs_past_its_deadline_is_answered_then() -> None:
    """A batch that hangs does not hang its callers: each gets Expired at its deadline,
    and the result that comes later is dropped."""

    async def main() -> None:
        rec = Recorder()
        b: Batcher[int, int] = Batcher(rec, max_batch_size=8, stall_s=0.05)
        await b.start()
        rec.hold()
        running = b.submit(1, deadline=time.monotonic() + 0.1)
        await until(lambda: len(rec.batches) == 1)
        with pytest.raises(Expired):
            await running
        assert b.busy and b.stalled  # still held, past stall_s
        rec.release()
        await until(lambda: not b.busy)
        assert not b.stalled and await b(2) == 4
        await b.stop()

    run(main())


def test_admission_sheds_what_would_wait_too_long_at_once() -> None:
    """The queue learns what a unit costs from back-to-back batches and its admission refuses a
    request whose expected wait is over ``max_queue_wait_ms`` or its own deadline; what it
    admits, submitted, is held only to the bound."""
    from app.inference.queue_contract import Overloaded

    async def main() -> None:
        def slow(items: list[int]) -> list[int]:
            time.sleep(0.004 * len(items))  # 4 ms a unit
            return items

        b: Batcher[int, int] = Batcher(slow, max_batch_size=4, max_queue=1000,
                                       max_queue_wait_ms=100)  # fmt: skip
        await b.start()
        assert await b(0) == 0  # nothing ahead: always admitted
        futures = [b.submit(k) for k in range(1, 13)]  # 12 units at 4 ms: batches back to back
        await asyncio.gather(*futures)
        assert 0.0035 < b.unit_cost_s < 0.05, b.unit_cost_s  # a sleep is never shorter
        accepted, refused = [], []
        for k in range(60):  # 60 units ≈ 240 ms: the tail would wait longer than 100 ms
            try:
                b.admit()
            except Overloaded as exc:
                refused.append(exc)
            else:
                accepted.append(b.submit(k))
        # admitted: as many as fit in 100 ms at the learned cost (no batch ran meanwhile)
        assert abs(len(accepted) - 0.1 / b.unit_cost_s) <= 2 and refused, len(accepted)
        assert all(exc.expected_wait_s > 0.1 for exc in refused)
        # a tighter deadline than max_queue_wait refuses sooner
        with pytest.raises(Overloaded, match="over the"):
            b.admit(1, deadline=time.monotonic() + 0.01)
        late = b.submit(99, deadline=time.monotonic() + 10)  # submit itself holds the bound only
        assert len(await asyncio.gather(*accepted, late)) == len(accepted) + 1  # all served
        assert await b(100) == 100  # drained: admitted again
        await b.stop()

    run(main())


def test_failures_in_a_row_are_counted_until_a_batch_succeeds() -> None:
    async def main() -> None:
        broken = threading.Event()
        broken.set()

        def fn(items: list[int]) -> list[int]:
            if broken.is_set():
                raise RuntimeError("session failed")
            return items

        b: Batcher[int, int] = Batcher(fn)
        await b.start()
        for _ in range(2):
            with pytest.raises(RuntimeError):
                await b(1)
        assert b.failures_in_row == 2
        broken.clear()
        assert await b(3) == 3 and b.failures_in_row == 0
        await b.stop()

    run(main())
