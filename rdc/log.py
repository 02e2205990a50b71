"""Logging set-up: a readable terminal, and everything (native libraries too) in a log file.

Every command that does heavy work writes its full log to a file: `--log FILE`, else the default
`<workspace>/logs/rdc.log` (`default_log_path`). What C++ libraries print (COLMAP's glog lines,
open3d, ffmpeg) goes to that file; the terminal shows it only with `-vv`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
from pathlib import Path

LOG_NAME = Path("logs") / "rdc.log"

_console = None  # the terminal's stream, kept when fd 1 and 2 are sent to the log file
_log_file: Path | None = None  # the file the current command logs to, if any


def default_log_path(folder: str | Path) -> Path:
    """The log file of a workspace (or of any output folder of a command): `<folder>/logs/rdc.log`."""
    return Path(folder) / LOG_NAME


def log_file_path() -> Path | None:
    """The log file the current command writes to (None when it keeps no log)."""
    return _log_file


def console_stream():
    return _console if _console is not None else sys.stderr


class _StepFormatter(logging.Formatter):
    """-v: `[step] message` (the logger's last name), warnings marked; the default shows the message."""

    def format(self, record: logging.LogRecord) -> str:
        message = super().format(record)
        where = record.name.rsplit(".", 1)[-1]
        level = "" if record.levelno < logging.WARNING else f"{record.levelname.lower()}: "
        return f"[{where}] {level}{message}"


class _ConsoleHandler(logging.StreamHandler):
    """The terminal's handler: while progress bars are drawn (tqdm), a line is written above them
    (tqdm.write clears the bars, writes the line, draws them again), never glued to a bar."""

    def emit(self, record: logging.LogRecord) -> None:
        tqdm = sys.modules.get("tqdm")  # no bar was ever drawn unless tqdm was imported
        if tqdm is None or not len(getattr(tqdm.tqdm, "_instances", ())):
            if tqdm is not None and _is_tty(self.stream):
                self.stream.write("\r")  # a closed lower bar leaves the cursor mid-line
            super().emit(record)
            return
        try:
            tqdm.tqdm.write(self.format(record), file=self.stream)
            self.flush()
        except RecursionError:
            raise
        except Exception:
            self.handleError(record)


def _is_tty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def text_table(rows: list[tuple], indent: str = "") -> str:
    """Rows as aligned plain-text columns (two spaces apart)."""
    rows = [tuple(str(cell) for cell in row) for row in rows]
    widths = [max(len(row[i]) for row in rows if i < len(row)) for i in range(max(map(len, rows), default=0))]
    return "\n".join(indent + "  ".join(f"{cell:<{w}}" for cell, w in zip(row, widths)).rstrip() for row in rows)


def markdown_as_text(markdown: str) -> str:
    """Markdown for a terminal: its tables as aligned columns (text_table), `#` titles and `**` marks
    dropped, the rest as written."""
    out, table = [], []

    def flush() -> None:
        if table:
            out.append(text_table(table, indent="  "))
            table.clear()

    for line in markdown.splitlines():
        if line.startswith("|"):
            cells = tuple(cell.strip() for cell in line.strip().strip("|").split("|"))
            if not all(set(cell) <= set("-: ") for cell in cells):
                table.append(cells)
            continue
        flush()
        out.append(line.lstrip("#").strip().replace("**", "") if line.startswith("#") else line.replace("**", ""))
    flush()
    return "\n".join(out).strip("\n")


def labelled(names, values, digits: int = 6) -> str:
    """`fx 499.64, fy 499.64, cx 320, cy 240`: figures with their names (human())."""
    return ", ".join(f"{name} {human(value, digits)}" for name, value in zip(names, values))


def setup_logging(verbosity: int = 0, log_file: str | Path | None = None) -> None:
    """Default: a line per step and its main figures; -v: details; -vv: also native libraries' logs."""
    global _log_file
    root = logging.getLogger("rdc")
    for handler in list(root.handlers):
        root.removeHandler(handler)
        if isinstance(handler, logging.FileHandler):
            handler.close()
    root.setLevel(logging.DEBUG)
    root.propagate = False
    console = _ConsoleHandler(console_stream())
    console.setLevel(logging.INFO if verbosity == 0 else logging.DEBUG)
    console.setFormatter(logging.Formatter("%(message)s") if verbosity == 0 else _StepFormatter("%(message)s"))
    root.addHandler(console)
    _log_file = Path(log_file) if log_file else None
    if _log_file:
        _log_file.parent.mkdir(parents=True, exist_ok=True)
        handler = logging.FileHandler(_log_file)
        handler.setLevel(logging.DEBUG)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root.addHandler(handler)
    # Native INFO lines are wanted where they end up in a file, or on the terminal with -vv. COLMAP's
    # glog reads GLOG_minloglevel when pycolmap loads: a command that never imports it (rdc steps,
    # rdc status) does not pay for its import here.
    level = 0 if verbosity >= 2 or log_file else 2
    pycolmap = sys.modules.get("pycolmap")
    if pycolmap is None:
        os.environ["GLOG_minloglevel"] = str(level)
    else:
        with contextlib.suppress(AttributeError):
            pycolmap.logging.minloglevel = level


def _fd_of(stream) -> int | None:
    try:
        return stream.fileno()
    except (AttributeError, OSError, ValueError):  # pytest's capture, io.StringIO
        return None


@contextlib.contextmanager
def native_output_to(log_file: str | Path | None):
    """Send what C++ libraries print on fd 1 and 2 to `log_file` (os.devnull when None); Python's
    own output (print, logging, progress bars, tracebacks) keeps going to the terminal."""
    global _console
    target = str(log_file) if log_file else os.devnull
    sys.stdout.flush()
    sys.stderr.flush()
    saved = {1: os.dup(1), 2: os.dup(2)}
    swapped = {}
    for name, fd in (("stdout", 1), ("stderr", 2)):
        stream = getattr(sys, name)
        if _fd_of(stream) == fd:  # a real terminal or pipe: keep it on a copy of the fd
            swapped[name] = stream
            setattr(sys, name, os.fdopen(os.dup(saved[fd]), "w", buffering=1,
                                         encoding=stream.encoding, errors=stream.errors))
    previous_console = _console
    _console = sys.stderr
    handlers = [h for h in logging.getLogger("rdc").handlers
                if isinstance(h, logging.StreamHandler) and not isinstance(h, logging.FileHandler)]
    old_streams = [h.stream for h in handlers]  # (setStream returns None when the stream is the same)
    for handler in handlers:
        handler.setStream(_console)
    if log_file:
        Path(log_file).parent.mkdir(parents=True, exist_ok=True)
    log_fd = os.open(target, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    os.dup2(log_fd, 1)
    os.dup2(log_fd, 2)
    os.close(log_fd)
    try:
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[1], 1)
        os.dup2(saved[2], 2)
        os.close(saved[1])
        os.close(saved[2])
        for handler, stream in zip(handlers, old_streams):
            handler.setStream(stream)
        for name, stream in swapped.items():
            getattr(sys, name).close()
            setattr(sys, name, stream)
        _console = previous_console


def human(value, digits: int = 3) -> str:
    """A number for people: 3 significant digits, thousands separated, no 17-digit floats;
    dicts and lists element-wise (`a: 1.23, b: 4`)."""
    if isinstance(value, dict):
        return ", ".join(f"{k}: {human(v, digits)}" for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(human(v, digits) for v in value) + "]"
    if isinstance(value, bool) or not isinstance(value, (int, float)) and not hasattr(value, "__float__"):
        return str(value)
    if isinstance(value, int) or (hasattr(value, "dtype") and value.dtype.kind in "iu"):
        return f"{int(value):,}"
    number = float(value)
    if not math.isfinite(number) or number == 0:
        return f"{number:g}"
    magnitude = math.floor(math.log10(abs(number)))
    if magnitude >= digits:
        return f"{round(number):,}"
    if magnitude < -4:
        return f"{number:.{digits}g}"
    decimals = max(0, digits - 1 - magnitude)
    text = f"{number:.{decimals}f}"
    short = text.rstrip("0").rstrip(".") if "." in text else text
    return short if float(short) == number else text  # 2.0 -> "2", but 2.996 -> "3.00"


def write_crash_log(exc: BaseException) -> Path | None:
    """The full trace of an unexpected exception, appended to the command's log file (else to a new file in
    the temporary folder): its path, or None when nothing could be written (a full disk)."""
    import tempfile
    import time
    import traceback

    text = f"{time.strftime('%Y-%m-%d %H:%M:%S')} CRASH {type(exc).__name__}: {exc}\n" + \
        "".join(traceback.format_exception(exc))
    spare = Path(tempfile.gettempdir()) / f"rdc-crash-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
    for path in ([_log_file] if _log_file else []) + [spare]:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "a") as handle:
                handle.write(text)
            return path
        except OSError:
            continue
    return None


def duration(seconds: float) -> str:
    """`40 s`, `7 min`, `1.5 h`: an estimate, rounded as one."""
    if seconds < 90:
        return f"{max(seconds, 1):.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"
