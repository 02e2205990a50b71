"""The small interface every pipeline step has, and the context its `run` receives."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

from tqdm import tqdm

from rdc.log import console_stream
from rdc.workspace import Workspace


@dataclass(frozen=True)
class Step:
    name: str
    doc: str  # one line, shown by `rdc steps`
    run: Callable[["Context"], None]
    # Config keys (top-level) whose values the step depends on; its own section first.
    config_keys: tuple[str, ...] = ()
    # Paths inside the user's input folder that the step reads (a new video there makes it stale).
    inputs: tuple[str, ...] = ()
    # Workspace-relative artifacts the step reads and writes.
    reads: tuple[str, ...] = ()
    writes: tuple[str, ...] = ()
    # Dotted config keys holding paths of files the step reads (a manual fix the user drops in).
    config_files: tuple[str, ...] = ()


@dataclass
class Context:
    config: dict
    workspace: Workspace
    step: Step
    report: dict = field(default_factory=dict)

    @property
    def section(self) -> dict:
        return self.config.get(self.step.name, {})

    @property
    def log(self) -> logging.Logger:
        return logging.getLogger(f"rdc.{self.step.name}")

    def input(self, rel: str = "") -> Path:
        return Path(self.config["input"]) / rel

    def read(self, artifact: str) -> Path:
        return self.workspace.path(artifact)

    def output(self, artifact: str, directory: bool = False) -> Path:
        """Where to write `artifact`: a temporary name, moved into place when the step succeeds."""
        if artifact not in self.step.writes:
            raise ValueError(f"step {self.step.name} does not declare {artifact!r} in writes")
        path = self.workspace.tmp_path(artifact)
        if directory:
            path.mkdir(parents=True, exist_ok=True)
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
        return path

    def progress(self, iterable: Iterable, desc: str, total: int | None = None, unit: str = "it"):
        return tqdm(iterable, desc=f"{self.step.name}: {desc}", total=total, unit=unit,
                    leave=False, dynamic_ncols=True, file=console_stream(),
                    # None: no bar when the terminal is not a TTY (logs and CI stay readable)
                    disable=None if logging.getLogger("rdc").isEnabledFor(logging.WARNING) else True)
