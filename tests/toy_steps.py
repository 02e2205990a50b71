"""Three tiny real steps to exercise the engine (used in-process and from a killed subprocess)."""

import os
import signal
import sys

from rdc.step import Step


def _count(ctx):
    numbers = ctx.input("numbers.txt").read_text().split()
    ctx.output("count.txt").write_text(str(len(numbers) * ctx.config["toy"]["factor"]))
    ctx.report["numbers"] = len(numbers)


def _double(ctx):
    value = int(ctx.read("count.txt").read_text())
    out = ctx.output("double", directory=True)
    (out / "value.txt").write_text(str(2 * value))
    if os.environ.get("RDC_TOY_KILL") == "1":
        (out / "partial.txt").write_text("half-written")
        os.kill(os.getpid(), signal.SIGKILL)


def _report(ctx):
    value = (ctx.read("double") / "value.txt").read_text()
    ctx.output("report.txt").write_text(f"value={value}\n")


TOY_STEPS = [
    Step("count", "count the input numbers", _count, config_keys=("toy",), inputs=("numbers.txt",),
         writes=("count.txt",)),
    Step("double", "double the count", _double, reads=("count.txt",), writes=("double",)),
    Step("report", "write a report", _report, reads=("double",), writes=("report.txt",)),
]


def toy_config(root):
    return {"input": str(root / "input"), "workspace": str(root / "ws"), "output": str(root / "out"),
            "toy": {"factor": 1}}


if __name__ == "__main__":  # python toy_steps.py ROOT: run the toy pipeline (the test kills it)
    from pathlib import Path

    from rdc.pipeline import Pipeline

    Pipeline(toy_config(Path(sys.argv[1])), TOY_STEPS).run()
