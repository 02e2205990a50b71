"""The one progress helper of rdc: a bar on the terminal, rate-limited lines in the log.

`progress(iterable, desc, total, unit)` wraps a loop (or, without an iterable, is updated by hand
with `.update(n)`, from a callback say); `watch(desc, total, count)` follows work done inside a
blocking library call by polling `count()` from a thread. On a terminal (the console stream of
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

from rdc.log import console_stream, human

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
def watch(desc: str, total: int | None, count: Callable[[], int | None], unit: str = "it",
          logger: str = "rdc.progress"):
    """Progress of a blocking call: `count()` is polled every POLL_EVERY_S seconds from a thread
    (None or an exception: no news); yields the Progress, which a callback may update as well."""
    bar = Progress(None, desc, total, unit, logger)
    stop = threading.Event()

    def poll() -> None:
        while not stop.wait(POLL_EVERY_S):
            with contextlib.suppress(Exception):
                value = count()
                if value is not None:
                    bar.set_count(int(value))

    thread = threading.Thread(target=poll, daemon=True)
    thread.start()
    try:
        yield bar
    finally:
        stop.set()
        thread.join()
        with contextlib.suppress(Exception):
            value = count()
            if value is not None:
                bar.set_count(int(value))
        bar.close()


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
