"""The ordered list of steps, their done/stale/pending state, and running what needs to run."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
import uuid
from dataclasses import dataclass
from functools import lru_cache
from importlib import metadata
from pathlib import Path

from rdc.config import changed_options, jsonable, section_hash
from rdc.executor import seed_random_generators
from rdc.errors import UserError
from rdc.log import human
from rdc.progress import MemoryPeak, RunClock, heartbeat
from rdc.step import Context, Step
from rdc.workspace import Workspace, digest, remove_path

log = logging.getLogger("rdc.pipeline")


def default_steps() -> list[Step]:
    """The pipeline, in order. Steps are added here as they are implemented."""
    from rdc.steps import ALL_STEPS

    return list(ALL_STEPS)


@dataclass
class StepState:
    step: Step
    state: str  # "done", "stale" or "pending"
    reason: str = ""


@lru_cache(maxsize=1)
def package_versions() -> dict[str, str]:
    versions = {}
    for name in ("rdc", "numpy", "scipy", "pycolmap", "open3d", "opencv-python-headless", "laspy"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return versions


class Pipeline:
    def __init__(self, config: dict, steps: list[Step] | None = None):
        self.config = config
        self.steps = default_steps() if steps is None else steps
        self.workspace = Workspace(config["workspace"])
        self._executor = None  # made when a step first runs (a Dask cluster is not started for nothing)
        names = [s.name for s in self.steps]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate step names in {names}")

    # --- dependencies ---------------------------------------------------------------------------
    def step(self, name: str) -> Step:
        for step in self.steps:
            if step.name == name:
                return step
        import difflib

        close = difflib.get_close_matches(name, [s.name for s in self.steps], n=1)
        raise UserError(f"unknown step '{name}'; {f'did you mean {close[0]}? ' if close else ''}`rdc steps` "
                        "lists them: " + ", ".join(s.name for s in self.steps))

    def producers(self, step: Step) -> dict[str, Step]:
        """For each artifact the step reads, the last earlier step that writes it."""
        index = self.steps.index(step)
        found = {}
        for artifact in step.reads_for(self.config):
            for earlier in reversed(self.steps[:index]):
                if artifact in earlier.writes:
                    found[artifact] = earlier
                    break
        return found

    def _input_digests(self, step: Step) -> dict[str, str]:
        digests = {f"input:{rel}": digest(Path(self.config["input"]) / rel) for rel in step.inputs}
        partial = dict(step.partial_reads)
        digests.update({artifact: partial[artifact](self.workspace.root) if artifact in partial
                        else digest(self.workspace.path(artifact)) for artifact in step.reads_for(self.config)})
        for key in step.config_files:
            value = self.config
            for part in key.split("."):
                value = value.get(part) if isinstance(value, dict) else None
            if value:
                digests[f"file:{key}"] = digest(Path(value))
        return digests

    # --- state ----------------------------------------------------------------------------------
    def states(self) -> list[StepState]:
        states: dict[str, StepState] = {}
        for step in self.steps:
            states[step.name] = self._state(step, states)
        return list(states.values())

    def state(self, name: str) -> StepState:
        return {s.step.name: s for s in self.states()}[name]

    def _state(self, step: Step, known: dict[str, StepState]) -> StepState:
        since = running_since(self.workspace, step.name)
        if since:
            return StepState(step, "running", f"since {since}")
        manifest = self.workspace.read_manifest(step.name)
        if manifest is None:
            return StepState(step, "pending")
        if manifest.get("config_hash") != section_hash(self.config, step.config_keys):
            changed = changed_options(manifest.get("config", {}), self.config, step.config_keys)
            if changed:
                return StepState(step, "stale", f"config changed: {', '.join(changed)}")
        partial = dict(step.partial_reads)
        whole = {a: s for a, s in self.producers(step).items() if a not in partial}
        for upstream in {s.name: s for s in whole.values()}.values():
            up_state = known[upstream.name]
            if up_state.state != "done":
                return StepState(step, "stale", f"upstream {upstream.name} is {up_state.state}")
            up_manifest = self.workspace.read_manifest(upstream.name) or {}
            if manifest.get("upstream", {}).get(upstream.name) != up_manifest.get("run_id"):
                return StepState(step, "stale", f"upstream {upstream.name} reran")
        recorded = manifest.get("inputs", {})
        for key, value in self._input_digests(step).items():
            if recorded.get(key) != value:
                return StepState(step, "stale", f"input {key} changed")
        for artifact in step.writes:
            if artifact in manifest.get("outputs", []) and not self.workspace.path(artifact).exists():
                return StepState(step, "stale", f"output {artifact} missing")
        return StepState(step, "done")

    # --- running --------------------------------------------------------------------------------
    @property
    def executor(self):
        if self._executor is None:
            from rdc.executor import make_executor

            self._executor = make_executor(self.config.get("executor"))
            if self._executor.kind != "local" or self._executor.workers:
                log.info(f"executor: {self._executor.describe()}")
        return self._executor

    def close(self) -> None:
        """Stop the executor's workers (a LocalCluster), if any were started."""
        if self._executor is not None:
            self._executor.close()
            self._executor = None

    def select(self, only: str | None = None, start: str | None = None,
               until: str | None = None) -> list[Step]:
        if only:
            return [self.step(only)]
        names = [s.name for s in self.steps]
        first = names.index(self.step(start).name) if start else 0
        last = names.index(self.step(until).name) if until else len(names) - 1
        if first > last:
            raise UserError(f"--from {start} comes after --until {until}")
        return self.steps[first:last + 1]

    def to_run(self, only: str | None = None, start: str | None = None, until: str | None = None,
               force: bool = False) -> list[str]:
        """The steps `run` with these arguments would run (the selected ones not done), in order."""
        states = {s.step.name: s.state for s in self.states()}
        return [s.name for s in self.select(only, start, until) if _runs(states[s.name], force, only)]

    def run(self, only: str | None = None, start: str | None = None, until: str | None = None,
            force: bool = False, estimate: dict | None = None) -> list[str]:
        """Run the selected steps that are stale or pending (all with `force`, `only` always); `estimate`:
        rdc check's seconds per step, for the run's time left. `outcomes`: (step, result, time) of each;
        `measured`: the wall seconds and peak memory (GB) of each step that ran."""
        ran = []
        self.outcomes, self.measured = [], {}
        selected = self.select(only, start, until)
        clock = RunClock([s.name for s in selected], estimate)
        if any(s.name == "georegister" for s in selected) and self.config.get("lidar") == "none" and \
                self.config.get("scale_reference", {}).get("kind", "none") == "none":
            log.warning("no scan and no scale_reference: the dataset will be in metres only if GPS georegisters "
                        "the model (georegister says so); otherwise in an arbitrary unit (docs/guide.md, "
                        "'Units and scale')")
        for k, step in enumerate(selected, 1):
            label = f"[{k}/{len(selected)}] {step.name}"
            state = self.state(step.name)
            if not _runs(state.state, force, only):
                log.info(f"{label}: done, skipped")
                clock.skip(step.name)
                self.outcomes.append((step.name, "skipped (done)", ""))
                continue
            self._check_upstream(step)
            log.info(f"{label}: running{_why(state)}{clock.left_text(step.name)}")
            manifest = self.run_step(step, label, clock)
            self.outcomes.append((step.name, "ran", f"{manifest['wall_s']:.1f} s"))
            self.measured[step.name] = {"wall_s": manifest["wall_s"], "peak_rss_gb": manifest["peak_rss_gb"]}
            ran.append(step.name)
        return ran

    def _check_upstream(self, step: Step) -> None:
        states = {s.step.name: s for s in self.states()}
        for upstream in {s.name for s in self.producers(step).values()}:
            up = states[upstream]
            if up.state == "pending":
                raise UserError(f"{step.name} needs {upstream}, which has not run: "
                                f"rdc run --until {upstream}")
            if up.state == "stale":
                log.warning(f"{step.name}: upstream {upstream} is stale ({up.reason})")

    def run_step(self, step: Step, label: str | None = None, clock: "RunClock | None" = None) -> dict:
        ws = self.workspace
        ws.root.mkdir(parents=True, exist_ok=True)
        ws.clear_tmp(list(step.writes))
        inputs = self._input_digests(step)
        upstream = {s.name: (ws.read_manifest(s.name) or {}).get("run_id")
                    for s in self.producers(step).values()}
        fingerprint = hashlib.blake2b(json.dumps([section_hash(self.config, step.config_keys), inputs],
                                                 sort_keys=True).encode(), digest_size=16).hexdigest()
        ctx = Context(self.config, ws, step, fingerprint=fingerprint, executor=self.executor)
        started = time.time()
        marker = _running_marker(ws, step.name)
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.write_text(f"{os.getpid()} {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(started))}")
        seed_random_generators()
        memory = MemoryPeak()
        try:
            with heartbeat(label or step.name, clock, step.name), memory:
                step.run(ctx)
        except BaseException:
            ws.clear_tmp(list(step.writes))  # the previous outputs and manifest stay: a failed rerun changes nothing
            raise
        finally:
            marker.unlink(missing_ok=True)
        ws.forget(step.name)  # from here the outputs change: not done until the new manifest is written
        ws.commit(list(step.writes))
        remove_path(ws.resume_path(step.name))
        manifest = {
            "step": step.name,
            "run_id": uuid.uuid4().hex,
            "config_hash": section_hash(self.config, step.config_keys),
            "config": {k: jsonable(self.config.get(k)) for k in step.config_keys},
            "inputs": inputs,
            "upstream": upstream,
            "outputs": [a for a in step.writes if ws.path(a).exists()],
            "started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(started)),
            "wall_s": round(time.time() - started, 3),
            "peak_rss_gb": round(memory.gb, 3),
            "versions": package_versions(),
            "report": ctx.report,
        }
        ws.write_manifest(step.name, manifest)
        if clock is not None:
            clock.finished(step.name, manifest["wall_s"])
        log.info(f"{label or step.name}: done in {manifest['wall_s']:.1f} s (peak memory {memory.gb:.2f} GB)")
        if ctx.report:
            log.debug(f"{step.name}: {human(ctx.report)}")
        return manifest


def _runs(state: str, force: bool, only: str | None) -> bool:
    return state != "done" or force or bool(only)


def _why(state: StepState) -> str:
    """` (stale: config changed: sfm)`; nothing for a pending step (running is what it is about to do)."""
    if state.state == "pending":
        return ""
    if state.state == "done":
        return " (done; forced)"
    return f" ({state.state}: {state.reason})" if state.reason else f" ({state.state})"


def _running_marker(workspace: Workspace, step_name: str) -> Path:
    return workspace.manifest_path(step_name).with_suffix(".running")


def running_since(workspace: Workspace, step_name: str) -> str | None:
    """When the step now running started (its marker names a live process), else None."""
    marker = _running_marker(workspace, step_name)
    try:
        pid, since = marker.read_text().split(" ", 1)
        os.kill(int(pid), 0)
    except (OSError, ValueError):
        return None
    return since
