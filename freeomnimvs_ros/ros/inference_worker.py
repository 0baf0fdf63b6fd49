"""A single worker thread that processes only the newest submitted item (pure Python).

The depth node hands every synchronised image set to :class:`LatestWorker`
from its executor callbacks; :meth:`LatestWorker.submit` never blocks. The
worker holds **one** pending slot: a set submitted while another is waiting
replaces it (the replaced one is counted in ``dropped_stale``), so the newest
complete set wins and memory is bounded whatever the input rate (at most one
item in progress plus one pending).

``min_period_s`` caps the rate: an item is started no sooner than
``min_period_s`` after the previous one started, and while it waits, newer
submissions replace it as usual (counted in ``dropped_stale``), so the set
processed at the end of the wait is still the newest one.

:meth:`LatestWorker.poke` wakes the worker without an item, to run the
``prepare`` hook (the node applies calibration changes there, so the sweep
table is rebuilt on this thread and never in a callback). Exceptions of
``process`` / ``prepare`` are counted and handed to ``on_error``; the thread
keeps running.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Callable, Generic, TypeVar

__all__ = ["LatestWorker"]

T = TypeVar("T")
_WAIT_SLICE_S = 60.0  # the longest single wait for a rate-capped item (any cap still holds: it loops)


class LatestWorker(Generic[T]):
    def __init__(
        self,
        process: Callable[[T], None],
        *,
        prepare: Callable[[], None] | None = None,
        on_error: Callable[[BaseException], None] | None = None,
        name: str = "inference-worker",
        min_period_s: float = 0.0,
    ) -> None:
        if not (math.isfinite(min_period_s) and min_period_s >= 0):
            raise ValueError(f"min_period_s must be finite and >= 0, got {min_period_s!r}")
        self.min_period_s = float(min_period_s)
        self._last_start: float | None = None  # monotonic time the last item started
        self._process = process
        self._prepare = prepare
        self._on_error = on_error
        self._cond = threading.Condition()
        self._pending: T | None = None
        self._has_pending = False
        self._poked = False
        self._stop = False
        self._busy = False
        self.submitted = 0
        self.processed = 0
        self.dropped_stale = 0
        self.errors = 0
        # (time.monotonic(), "Type: message") of the last failure, or None: one tuple, so that another
        # thread never reads the time of one failure with the text of another
        self.last_failure: tuple[float, str] | None = None
        self.last_process_s = 0.0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ public

    def submit(self, item: T) -> bool:
        """Queue ``item`` (replacing a pending one). Returns False if one was replaced."""
        with self._cond:
            if self._stop:
                return False
            replaced = self._has_pending
            if replaced:
                self.dropped_stale += 1
            self._pending = item
            self._has_pending = True
            self.submitted += 1
            self._cond.notify()
        return not replaced

    def set_min_period(self, min_period_s: float) -> None:
        """Change the rate cap while running: the next item may start ``min_period_s`` after the last
        one started (at once if that is past), so lifting a long cap does not wait out the old one."""
        if not (math.isfinite(min_period_s) and min_period_s >= 0):
            raise ValueError(f"min_period_s must be finite and >= 0, got {min_period_s!r}")
        with self._cond:
            self.min_period_s = float(min_period_s)
            self._cond.notify_all()

    def _next_start(self) -> float:
        """Monotonic time before which no item is started (the rate cap)."""
        return 0.0 if self._last_start is None else self._last_start + self.min_period_s

    def poke(self) -> None:
        """Wake the worker to run ``prepare`` even without an item."""
        with self._cond:
            self._poked = True
            self._cond.notify()

    @property
    def busy(self) -> bool:
        with self._cond:
            return self._busy or self._has_pending

    def wait_idle(self, timeout: float) -> bool:
        """Block until nothing is pending or in progress (for tests and shutdown)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._busy or self._has_pending or self._poked:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
        return True

    def stop(self, timeout: float = 5.0) -> bool:
        """Stop the thread (the pending item is discarded). Returns False if it did not end in time."""
        with self._cond:
            self._stop = True
            self._pending = None
            self._has_pending = False
            self._cond.notify_all()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout)
        return not self._thread.is_alive()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    # ----------------------------------------------------------- private

    def _run(self) -> None:
        while True:
            with self._cond:
                while True:
                    if self._stop:
                        return
                    has_item = self._has_pending and time.monotonic() >= self._next_start()
                    if has_item or self._poked:  # a poke is not held back by the rate cap
                        break
                    # in slices: a rate cap's period may exceed the longest wait a thread can make
                    # (threading.TIMEOUT_MAX), and a wait past it raises and would end the worker
                    self._cond.wait(min(self._next_start() - time.monotonic(), _WAIT_SLICE_S)
                                    if self._has_pending else None)
                self._poked = False
                self._busy = True
            item = None
            try:
                if self._prepare is not None:
                    self._guarded(self._prepare)
                # the item is taken after prepare: a sweep-table rebuild takes seconds, and the sets
                # that came meanwhile replaced the one pending when it began (the newest wins)
                with self._cond:
                    has_item = has_item and self._has_pending  # stop() may have discarded it
                    if has_item:
                        item, self._pending, self._has_pending = self._pending, None, False
                if has_item:
                    self._last_start = time.monotonic()  # the worker's own: read only on this thread
                    start = time.perf_counter()
                    ok = self._guarded(lambda: self._process(item))  # type: ignore[arg-type]
                    self.last_process_s = time.perf_counter() - start
                    if ok:
                        self.processed += 1
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()
                del item

    def _guarded(self, fn: Callable[[], None]) -> bool:
        try:
            fn()
            return True
        except Exception as exc:  # noqa: BLE001 - the worker must survive anything
            self.errors += 1
            self.last_failure = (time.monotonic(), f"{type(exc).__name__}: {exc}")
            if self._on_error is not None:
                try:
                    self._on_error(exc)
                except Exception:  # noqa: BLE001
                    pass
            return False
