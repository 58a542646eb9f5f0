"""The fixed-rate loop: drain the bus, one estimator cycle, send EST_*, tell systemd, save what was learned.

Deadlines are absolute, on ``time.monotonic``: cycle k is due at t0 + k * period, so sleep jitter never
accumulates. A cycle that ends after the next deadline is an overrun: the missed deadlines are counted and
skipped. A clock jump (the monotonic clock far ahead of the schedule, e.g. after a suspend) re-anchors the
schedule instead of replaying the missed cycles. Any exception inside a cycle (reopen, drain, step, send, fault
bookkeeping) is logged with the frame that caused it, if any, and the loop goes on. SIGTERM/SIGINT:
STOPPING=1, the learned stiffness is saved, exit 0. READY=1 goes out after the first full cycle whose frames
were sent on an open bus; until then STATUS= says why not (an interface that cannot be opened is retried for
ever: right on a car, where it may appear later).
"""
from __future__ import annotations

import ctypes
import gc
import logging
import math
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

from estimator import persistence
from estimator.bus import CanLink
from estimator.config import Config
from estimator.core import QUEUE_CAPACITY, Estimator
from estimator.sdnotify import Notifier

log = logging.getLogger(__name__)

STATUS_INTERVAL_S = 1.0  # [s] sd_notify STATUS= and debug log period
CLOCK_JUMP_PERIODS = 50  # a schedule this many periods behind (and at least 1 s) is a clock jump
PR_SET_TIMERSLACK = 29  # prctl(2)
LOGGED_EXCEPTIONS = 20  # exceptions logged with a traceback before only every 1000th is


def reduce_timer_slack() -> None:
    """Ask Linux for 1 us timer slack (default 50 us) so sleeps end closer to the deadline; best effort."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_TIMERSLACK, 1000, 0, 0, 0)
    except (OSError, AttributeError):
        pass


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGTERM and SIGINT set stop (the loop finishes its cycle, saves and exits 0)."""
    def handler(_signum, _frame):
        stop.set()  # nothing else: a handler must not take locks (logging) the interrupted code may hold
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def _describe(message) -> str:
    if message is None:
        return "no single frame"
    return (f"frame 0x{message.arbitration_id:X} dlc={len(message.data)} data={bytes(message.data).hex()}"
            f"{' extended' if message.is_extended_id else ''}{' fd' if message.is_fd else ''}"
            f"{' error' if message.is_error_frame else ''}")


class Daemon:
    """The loop around one Estimator and one CanLink (see the module docstring)."""

    def __init__(self, config: Config, estimator: Estimator, link: CanLink, notifier: Notifier, *,
                 state_file: Path | None = None, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, stop: threading.Event | None = None):
        self.config = config
        self.estimator = estimator
        self.link = link
        self.notifier = notifier
        self.state_file = state_file
        self.period = config.period_s
        self._clock = clock
        self._sleep = sleep
        self._stop = stop if stop is not None else threading.Event()
        self._saver: threading.Thread | None = None
        self.cycles = 0
        self.full_cycles = 0
        self.bus_cycles = 0
        self.overruns = 0
        self.clock_jumps = 0
        self.cycle_exceptions = 0
        self.ready = False

    # ------------------------------------------------------------------ control
    def request_stop(self, *_signal_args) -> None:
        """Stop after the current cycle (safe from a signal handler or another thread)."""
        self._stop.set()

    # ------------------------------------------------------------------ the loop
    def run(self, max_cycles: int | None = None) -> int:
        """Run until request_stop (or max_cycles); returns the exit code (0)."""
        clock, period = self._clock, self.period
        estimator, link, notifier = self.estimator, self.link, self.notifier
        watchdog_interval = notifier.watchdog_interval_s
        next_deadline = clock()
        next_watchdog = next_status = next_save = next_deadline
        next_save += self.config.estimator.save_interval_s
        overruns_at_ping, cycles_at_ping = 0, 0
        gc.collect()
        gc.freeze()  # start-up objects (numba, cantools: ~10^5) leave the collector: no 30 ms full passes

        stopped, cycle = self._stop.is_set, self.cycle
        jump_s = max(1.0, CLOCK_JUMP_PERIODS * period)
        while not stopped() and (max_cycles is None or self.cycles < max_cycles):
            now = clock()
            if now - next_deadline > jump_s:
                self.clock_jumps += 1
                log.warning("clock jumped %.3f s ahead of the schedule: re-anchoring the deadlines",
                            now - next_deadline)
                next_deadline = now
                next_watchdog = min(next_watchdog, now)
            cycle(now)
            if not self.ready and self.bus_cycles > 0:
                self.ready = True
                notifier.ready(estimator.summary())
                log.info("ready: %s", estimator.summary())

            end = clock()
            if watchdog_interval is not None and end >= next_watchdog:
                cycles = self.cycles - cycles_at_ping
                if self.overruns - overruns_at_ping <= max(1, cycles // 10):
                    notifier.watchdog()
                overruns_at_ping, cycles_at_ping = self.overruns, self.cycles
                next_watchdog = end + watchdog_interval
            if end >= next_status:
                if notifier.enabled or log.isEnabledFor(logging.DEBUG):  # the text only for someone to read it
                    self._report_status()
                next_status = end + STATUS_INTERVAL_S
            if self.state_file is not None and end >= next_save:
                self._save(background=True)
                next_save = end + self.config.estimator.save_interval_s

            next_deadline += period
            end = clock()
            if end > next_deadline:
                missed = int(math.floor((end - next_deadline) / period)) + 1
                self.overruns += missed
                estimator.note_overruns(missed)
                next_deadline += missed * period
            delay = next_deadline - clock()
            if delay > 0.0:
                self._sleep(delay)
        return self._shutdown()

    def _report_status(self) -> None:
        """STATUS= to systemd and the debug log: the estimator's summary and the link's drops."""
        summary = f"{self.estimator.summary()} send_drops={self.link.send_drops} rx_drops={self.link.rx_drops}"
        if not self.ready:  # READY=1 only once a cycle's frames reached an open bus: say why not yet
            summary = f"not ready: {self.not_ready_reason()}; {summary}"
        self.notifier.status(summary)
        log.debug("%s", summary)

    def not_ready_reason(self) -> str:
        """Why READY=1 has not been sent yet (for STATUS=)."""
        if not self.link.is_up:
            return self.link.down_reason or "CAN interface not open"
        return "no cycle has reached the bus yet"

    def _failed(self, what: str, message) -> None:
        """Log an exception with the frame that caused it (the first ones in full, then every 1000th)."""
        self.cycle_exceptions += 1
        if self.cycle_exceptions <= LOGGED_EXCEPTIONS or self.cycle_exceptions % 1000 == 0:
            log.exception("%s failed (%s); continuing [%d so far]", what, _describe(message),
                          self.cycle_exceptions)

    def _frame_failed(self, message) -> None:
        self._failed(f"frame in cycle {self.cycles}", message)

    def cycle(self, now: float) -> None:
        """One full cycle at now [s]: reconnect if due, drain the bus, step, send the EST_* frames."""
        estimator, link = self.estimator, self.link
        if not link.is_up:  # poll() reopens a link that is down once its backoff has elapsed
            try:
                link.poll()
            except Exception:  # noqa: BLE001 - a driver raising something unexpected on open must not stop the loop
                self._failed(f"reopening the interface in cycle {self.cycles}", None)
        try:
            if link.native:  # parsed arrays, one batch at a time, no Message per frame
                link.drain_frames(estimator.queue_frames, QUEUE_CAPACITY)
            else:  # each frame stamped with its receive time (as replay stamps it with the log's)
                link.drain_records(estimator.frame_queue, QUEUE_CAPACITY, self._frame_failed)
            estimator.cycle(now)
        except Exception:  # noqa: BLE001 - nothing may stop the loop
            self._failed(f"cycle {self.cycles}", None)
            self.cycles += 1
            return
        self.cycles += 1
        self.full_cycles += 1  # frames drained, the kernel stepped, outputs produced
        try:
            if link.send(estimator.out_frames):
                estimator.status_sent()
                self.bus_cycles += 1  # a full cycle whose frames reached the open bus
        except Exception:  # noqa: BLE001 - a driver raising something unexpected must not stop the loop
            self._failed(f"send in cycle {self.cycles - 1}", None)
        if link.new_faults or not link.is_up:  # plain attributes: nothing to note on a healthy link
            self._note_link_faults()

    def _note_link_faults(self) -> None:
        """BUS_FAULT and the bus errors of the link's new faults, BUS_FAULT while it is down."""
        estimator, link = self.estimator, self.link
        try:
            for _ in range(link.take_new_faults()):
                estimator.note_link_error()
            if not link.is_up:
                estimator.note_link_down()
        except Exception:  # noqa: BLE001
            self._failed(f"fault bookkeeping in cycle {self.cycles - 1}", None)

    # ------------------------------------------------------------------ persistence and stop
    def _save(self, *, background: bool) -> None:
        learned = self.estimator.learned_stiffness()
        if learned is None or self.state_file is None:
            return
        value = persistence.LearnedStiffness(*learned)
        if background:
            if self._saver is not None and self._saver.is_alive():
                return
            self._saver = threading.Thread(target=self._write, args=(value,), name="state-save", daemon=True)
            self._saver.start()
        else:
            self._write(value)

    def _write(self, value: persistence.LearnedStiffness) -> None:
        try:
            persistence.save(self.state_file, value)
            log.debug("saved learned stiffness to %s", self.state_file)
        except OSError as exc:
            log.warning("cannot save state to %s: %s", self.state_file, exc.strerror or exc)

    def _shutdown(self) -> int:
        self.notifier.stopping(f"stopping after {self.cycles} cycles; {self.estimator.summary()}")
        log.info("stopping after %d cycles (%d overruns)", self.cycles, self.overruns)
        if self._saver is not None:
            self._saver.join()
        self._save(background=False)
        self.link.close()
        return 0
