"""The one progress helper of rdc: a bar on the terminal, rate-limited lines in the log.

`progress(iterable, desc, total, unit)` wraps a loop (or, without an iterable, is updated by hand
with `.update(n)`, from a callback say); `watch(desc, total, count)` follows work done inside a
blocking library call by polling `count()` from a thread; `estimated(progress, desc, seconds)` one
that reports nothing, by its time against an estimate. On a terminal (the console stream of
rdc.log) it draws a tqdm bar that disappears when done; elsewhere (a pipe, CI, a test) it draws
nothing and writes a line every `LOG_EVERY_S` seconds, and one at the end, at DEBUG level: they land
in the log file, and on the terminal with -v.

Steps reach it through `ctx.progress(...)`; other code calls `rdc.progress.progress` directly.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sqlite3
import threading
import time
from typing import Callable, Iterable

from rdc.log import console_stream, duration, human

LOG_EVERY_S = 30.0
POLL_EVERY_S = 0.5


def _on_terminal() -> bool:
    stream = console_stream()
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def _columns() -> int | None:
    """None when the terminal knows its size (tqdm follows it), else 100 (a pseudo-terminal of size 0,
    on which tqdm would draw nothing)."""
    try:
        return None if os.get_terminal_size(console_stream().fileno()).columns > 0 else 100
    except (AttributeError, OSError, ValueError):
        return 100


def _elapsed(seconds: float) -> str:
    minutes, secs = divmod(int(round(seconds)), 60)
    return f"{minutes} min {secs:02d} s" if minutes else f"{seconds:.1f} s"


class Progress:
    """Counts work done; see the module's doc. Iterate over it, or call update() and close()."""

    def __init__(self, iterable: Iterable | None, desc: str, total: int | None = None, unit: str = "it",
                 logger: str = "rdc.progress"):
        if total is None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.iterable, self.desc, self.total, self.unit = iterable, desc, total, unit
        self.count = 0
        self._log = logging.getLogger(logger)
        self._started = self._last_line = time.monotonic()
        self._lock = threading.Lock()
        self._closed = False
        self._bar = None
        if _on_terminal():
            from tqdm import tqdm

            columns = _columns()
            self._bar = tqdm(total=total, desc=desc, unit=unit, leave=False, dynamic_ncols=columns is None,
                             ncols=columns, nrows=None if columns is None else 24, file=console_stream(),
                             mininterval=0.5)

    def __iter__(self):
        try:
            for item in self.iterable:
                yield item
                self.update()
        finally:
            self.close()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def update(self, n: int = 1) -> None:
        with self._lock:
            self.count += n
            if self._bar is not None:
                self._bar.update(n)
            elif time.monotonic() - self._last_line >= LOG_EVERY_S:
                self._last_line = time.monotonic()
                self._log.debug(self.line())

    def set_count(self, count: int) -> None:
        """Move to an absolute count (what a watched counter returns); never backwards."""
        if count > self.count:
            self.update(count - self.count)

    def line(self) -> str:
        """`desc: 12/40 frames (30 %), 8.1 s` as the log shows it."""
        done = human(self.count)
        if self.total:
            done += f"/{human(self.total)} {self.unit} ({100 * self.count / self.total:.0f} %)"
        else:
            done += f" {self.unit}"
        return f"{self.desc}: {done}, {_elapsed(time.monotonic() - self._started)}"

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self._bar is not None:
                self._bar.close()
        self._log.debug(self.line())


def progress(iterable: Iterable | None = None, desc: str = "", total: int | None = None, unit: str = "it",
             logger: str = "rdc.progress") -> Progress:
    return Progress(iterable, desc, total, unit, logger)


@contextlib.contextmanager
def _polled(bar: Progress, count: Callable[[], int | None]):
    """`bar` moved to `count()` every POLL_EVERY_S from a thread while the block runs and once more
    when it ends (None or an exception: no news), then closed."""
    stop = threading.Event()

    def move() -> None:
        with contextlib.suppress(Exception):
            value = count()
            if value is not None:
                bar.set_count(int(value))

    def poll() -> None:
        while not stop.wait(POLL_EVERY_S):
            move()

    thread = threading.Thread(target=poll, daemon=True)
    thread.start()
    try:
        yield bar
    finally:
        stop.set()
        thread.join()
        move()
        bar.close()


@contextlib.contextmanager
def watch(desc: str, total: int | None, count: Callable[[], int | None], unit: str = "it",
          logger: str = "rdc.progress"):
    """Progress of a blocking call: `count()` is polled every POLL_EVERY_S seconds from a thread
    (None or an exception: no news); yields the Progress, which a callback may update as well."""
    with _polled(Progress(None, desc, total, unit, logger), count) as bar:
        yield bar


@contextlib.contextmanager
def estimated(progress: Callable, desc: str, expected_s: float):
    """Progress of a blocking call that tells nothing (qhull, a max-flow): its seconds so far against
    `expected_s`, an estimate from measured rates, so the bar and its time left are estimates (the
    label says so); held at 99 % while the call runs past it, full when it returns. `progress` is a
    bar factory (ctx.progress, or `progress` above); one that gives no Progress (the geometry code's
    default) shows nothing."""
    total = max(1, int(round(expected_s)))
    bar = progress(None, f"{desc} (about {duration(expected_s)}, estimated)", total=total, unit="s")
    if not isinstance(bar, Progress):
        yield None
        return
    started, returned = time.monotonic(), threading.Event()

    def seconds() -> int:
        return total if returned.is_set() else min(int(time.monotonic() - started), int(0.99 * total))

    with _polled(bar, seconds):
        try:
            yield bar
        finally:
            returned.set()


def sqlite_rows(database, table: str) -> int | None:
    """Rows of `table` in an SQLite file that another library is writing (COLMAP's database): opened
    read-only and immutable, so that no lock is taken that could make the writer fail."""
    try:
        connection = sqlite3.connect(f"file:{database}?mode=ro&immutable=1", uri=True, timeout=0)
    except sqlite3.Error:
        return None
    try:
        return int(connection.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0])
    except sqlite3.Error:
        return None
    finally:
        connection.close()


# --- the whole run: its time left, and a heartbeat while a step runs ------------------------------
class RunClock:
    """Time left in a run: `rdc check`'s estimate of each step (seconds), scaled by how long the
    finished steps took against their estimates. The scale starts at 1 and is shrunk towards it by
    PRIOR_S of estimated time, so that one short step does not swing it."""

    PRIOR_S = 60.0

    def __init__(self, names: list[str], estimate: dict | None):
        self.known = bool(estimate)
        self.estimate = {name: float((estimate or {}).get(name, 0.0)) for name in names}
        self.pending = list(names)
        self.real_s = self.estimated_s = 0.0

    def scale(self) -> float:
        return (self.real_s + self.PRIOR_S) / (self.estimated_s + self.PRIOR_S)

    def skip(self, name: str) -> None:
        if name in self.pending:
            self.pending.remove(name)

    def finished(self, name: str, wall_s: float) -> None:
        self.skip(name)
        self.real_s += wall_s
        self.estimated_s += self.estimate.get(name, 0.0)

    def left_s(self, running: str | None = None, elapsed_s: float = 0.0) -> float | None:
        """Seconds left in the run, `running` (in pending) having run `elapsed_s` so far."""
        if not self.known:
            return None
        scale = self.scale()
        left = sum(self.estimate[n] for n in self.pending if n != running) * scale
        if running in self.pending:
            left += max(self.estimate[running] * scale - elapsed_s, 0.0)
        return left

    def left_text(self, running: str | None = None, elapsed_s: float = 0.0) -> str:
        left = self.left_s(running, elapsed_s)
        return "" if left is None else f"; the run: about {duration(left)} left"


HEARTBEAT_AFTER_S = 3.0
MEMORY_SAMPLE_S = 0.5
CHILDREN_EVERY = 10  # samples between two scans for child processes (a scan reads all of /proc: ~2 ms)


class MemoryPeak:
    """The peak resident memory of this process and its child processes (the local executor's
    workers, a LocalCluster's) while a step runs, sampled every MEMORY_SAMPLE_S from a thread (a
    spike shorter than that can be missed): per step, where the process's own maximum (ru_maxrss)
    only grows from step to step. `gb` once the block is left. Without psutil (it comes with
    dask.distributed), this process alone, on Linux."""

    def __enter__(self) -> "MemoryPeak":
        self.peak, self._samples, self._children = 0, 0, []
        self._stop = threading.Event()
        self._sample()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()
        return self

    def _resident_bytes(self) -> int:
        try:
            import psutil
        except ImportError:
            with open("/proc/self/statm") as statm:
                return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        me = psutil.Process()
        if self._samples % CHILDREN_EVERY == 0:
            self._children = me.children(recursive=True)
        self._samples += 1
        total = me.memory_info().rss
        for child in self._children:
            with contextlib.suppress(psutil.Error):
                total += child.memory_info().rss
        return total

    def _sample(self) -> None:
        with contextlib.suppress(Exception):
            self.peak = max(self.peak, self._resident_bytes())

    def _watch(self) -> None:
        while not self._stop.wait(MEMORY_SAMPLE_S):
            self._sample()

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self._sample()

    @property
    def gb(self) -> float:
        return self.peak / 1e9


@contextlib.contextmanager
def heartbeat(label: str, clock: RunClock | None = None, name: str | None = None):
    """While a step runs: on a terminal, after HEARTBEAT_AFTER_S, a status line `[9/14] register_lidar:
    1 min 05 s (the run: about 4 min left)` kept up to date every second, above the step's own bars;
    elsewhere a DEBUG line every LOG_EVERY_S (the log shows a long step is alive)."""
    started = time.monotonic()
    stop = threading.Event()
    logger = logging.getLogger(f"rdc.{name}" if name else "rdc.progress")

    def text() -> str:
        elapsed = time.monotonic() - started
        left = clock.left_text(name, elapsed) if clock is not None else ""
        return f"{label}: {_elapsed(elapsed)}{left.replace('; the run', ' (the run') + ')' if left else ''}"

    def beat() -> None:
        bar, last_line = None, started
        if stop.wait(HEARTBEAT_AFTER_S):
            return
        if _on_terminal():
            from tqdm import tqdm

            columns = _columns()
            bar = tqdm(total=None, bar_format="{desc}", desc=text(), leave=False, file=console_stream(),
                       dynamic_ncols=columns is None, ncols=columns, nrows=None if columns is None else 24)
        while not stop.wait(1.0):
            if bar is not None:
                bar.set_description_str(text())
            elif time.monotonic() - last_line >= LOG_EVERY_S:
                last_line = time.monotonic()
                logger.debug(f"still running: {text()}")
        if bar is not None:
            bar.close()

    thread = threading.Thread(target=beat, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
