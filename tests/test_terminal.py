"""What the terminal shows while a run draws progress bars (issue 27): a step run in a child process on
a pseudo-terminal, its stream replayed on a small screen model, and every log line on a line of its own."""

import fcntl
import os
import pty
import re
import struct
import subprocess
import sys
import termios
import textwrap
from pathlib import Path

from rdc.log import labelled, text_table
from rdc.progress import RunClock

ROOT = Path(__file__).resolve().parents[1]

DRIVER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from rdc.log import setup_logging
    from rdc.pipeline import Pipeline
    from rdc.step import Step

    def busy(ctx):
        for i in ctx.progress(range(16), "matching", unit="pair"):
            time.sleep(0.25)
            if i % 4 == 3:
                ctx.log.info(f"matched block {i // 4} of 4")
        ctx.output("out.txt").write_text("x")

    root = Path(sys.argv[1])
    setup_logging(0, None)
    steps = [Step("busy", "a step with a bar that logs", busy, writes=("out.txt",))]
    Pipeline({"input": str(root), "workspace": str(root / "ws"), "output": str(root / "out")}, steps).run(
        estimate={"busy": 8.0})
""")

BAR = re.compile(r"\d+/\d+ \[|\d+%\|")  # tqdm's `3/16 [00:01<...` or ` 25%|`


def run_on_a_pty(args: list[str], columns: int = 100) -> str:
    """The child's terminal output, as a pseudo-terminal of `columns` receives it."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, columns, 0, 0))
    child = subprocess.Popen(args, stdin=slave, stdout=slave, stderr=slave, close_fds=True, cwd=ROOT)
    os.close(slave)
    data = b""
    while True:
        try:
            chunk = os.read(master, 65536)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        data += chunk
    os.close(master)
    assert child.wait(timeout=60) == 0, data.decode(errors="replace")
    return data.decode(errors="replace")


def screen(stream: str) -> list[str]:
    """Every line the terminal ever held, as shown when the cursor left it: carriage return, newline,
    cursor up (ESC [ A) and erase to the end of the line (ESC [ K) as a VT100 does them."""
    rows, row, col, seen = [[]], 0, 0, []
    tokens = re.findall(r"\x1b\[\d*[A-Za-z]|\r|\n|[^\x1b\r\n]", stream)
    for token in tokens:
        if token == "\r":
            col = 0
        elif token == "\n":
            seen.append("".join(rows[row]).rstrip())
            row, col = row + 1, 0
            if row == len(rows):
                rows.append([])
        elif token.startswith("\x1b"):
            if token.endswith("A"):
                seen.append("".join(rows[row]).rstrip())
                row = max(row - 1, 0)
            elif token.endswith("K"):
                del rows[row][col:]
        else:
            line = rows[row]
            line.extend(" " * (col + 1 - len(line)))
            line[col] = token
            col += 1
    return seen + ["".join(r).rstrip() for r in rows]


def test_log_lines_never_share_a_line_with_a_bar(tmp_path):
    stream = run_on_a_pty([sys.executable, "-c", DRIVER, str(tmp_path)])
    assert BAR.search(stream), "no bar was drawn: the test would prove nothing"
    lines = screen(stream)
    for block in range(4):
        text = f"matched block {block} of 4"
        holding = [line for line in lines if text in line]
        assert holding and all(line == text for line in holding), holding
    assert any(line.startswith("[1/1] busy: running; the run: about 8 s left") for line in lines), lines
    assert any(line.startswith("[1/1] busy: done in") for line in lines), lines
    assert not any(BAR.search(line) and ("matched" in line or "[1/1]" in line) for line in lines)


def test_the_screen_model_sees_a_glued_line():
    """The check above fails on what issue 27 saw: a line written after a bar, without tqdm.write."""
    glued = "\rsfm: matching:   0%|     | 0/1770 [00:00<?, ?it/s]matching 60 images (exhaustive)\r\n"
    assert any(BAR.search(line) and "matching 60 images" in line for line in screen(glued))


def test_run_clock_scales_the_estimate_by_the_finished_steps():
    clock = RunClock(["a", "b", "c"], {"a": 100.0, "b": 100.0, "c": 0.0})
    assert clock.left_s() == 200.0
    clock.finished("a", 300.0)  # three times the estimate: the rest is scaled by (300 + 60) / (100 + 60)
    assert abs(clock.left_s() - 100.0 * 360 / 160) < 1e-9
    assert abs(clock.left_s("b", 50.0) - (100.0 * 360 / 160 - 50.0)) < 1e-9
    assert RunClock(["a"], None).left_text() == ""


def test_tables_and_labels_for_people():
    assert text_table([("step", "time"), ("sfm", "80.1 s"), ("export", "2.0 s")]).splitlines() == [
        "step    time", "sfm     80.1 s", "export  2.0 s"]
    assert labelled(("fx", "fy", "cx", "cy"), (499.64, 499.6401, 320.0, 240.5)) == \
        "fx 499.64, fy 499.640, cx 320, cy 240.5"


def test_a_silent_call_moves_its_bar_by_time_against_the_estimate(caplog):
    """rdc.progress.estimated: a blocking call that reports nothing (qhull, the max-flow) shows its
    seconds against an estimate, never full before it returns, full after; the log line says it was
    an estimate and how long it really took."""
    import logging
    import time

    from rdc.progress import estimated, progress

    caplog.set_level(logging.DEBUG, logger="rdc.progress")
    with estimated(progress, "tetrahedra", 60.0) as bar:
        time.sleep(1.3)
        assert 1 <= bar.count < 60
    assert bar.count == bar.total == 60
    with estimated(progress, "graph cut", 2.0) as late:
        time.sleep(3.2)  # runs past its estimate: held below full
        assert late.count == 1
    assert late.count == 2
    lines = [r.getMessage() for r in caplog.records if "graph cut" in r.getMessage()]
    assert lines and "estimated" in lines[-1] and re.search(r"\b3\.\d s$", lines[-1]), lines
    with estimated(lambda items, *a, **k: items, "no bar", 5.0) as nothing:
        assert nothing is None
