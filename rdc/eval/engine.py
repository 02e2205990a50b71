"""Running an evaluation over the frames, in this process or in worker processes.

The frames are cut into chunks of consecutive frames; a worker scores a chunk for every predictor
(each ground-truth map is read once) and sends back small per-chunk accumulators, which are merged
in frame order. At most two chunks per worker are in flight, so memory does not grow with the
number of frames.

Workers come from a fork server where there is one (Linux, macOS): a clean process that imported
this module once and forks each worker from it, so that workers start fast without inheriting
this process's threads (a fork of a process whose OpenCV or OpenMP pools have run can hang);
spawned elsewhere. They report nothing themselves: what they notice travels back with the
results, a UserError raised in a worker reaches the caller unchanged, and a worker that cannot
start or dies is a UserError, never a hang.
"""

from __future__ import annotations

import multiprocessing
import os
import resource
import time
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

from rdc.errors import UserError
from rdc.executor import Setup
from rdc.eval.align import SequenceFit
from rdc.eval.inputs import Prediction, load_gt
from rdc.eval.metrics import Accumulator, prepare_frame
from rdc.eval.protocols import Settings

FRAMES_PER_WORKER = 16  # --workers N: fewer frames than this per worker is not worth a process
# The default's own threshold, measured (benchmarks/eval.py, 2 cores shared with other jobs, KITTI-size
# frames): a worker costs 1.2 CPU s to start (its process, numba's cached kernels) against 10.8 ms a
# frame, so that below ~1000 frames a worker the extra CPU is over a tenth of the job; and on that
# loaded machine 2 workers were slower than one at every size tried (200: 10.9 vs 10.3 s wall, 1000:
# 23.6 vs 16.3 s). The default starts workers only on CPUs the load average says are idle.
DEFAULT_FRAMES_PER_WORKER = 1000
MAX_CHUNK = 128  # frames per task: a task sends back its histograms and error map (~8 MB at 1242x375)


@dataclass
class Job:
    dataset: Path
    predictions: dict  # name -> (path, interpolation)
    settings: Settings
    fpv: dict
    prescales: dict  # name -> {frame: odometry factor}
    map_shape: tuple


_STATE: dict = {}


def _init(job: Job) -> None:
    _STATE["job"] = job
    _STATE["preds"] = {name: Prediction(name, path, interpolation)
                       for name, (path, interpolation) in job.predictions.items()}


def _frames(chunk):
    """(index, frame, gt, {name: prediction}) of each frame of a chunk."""
    job, preds = _STATE["job"], _STATE["preds"]
    for index, frame in chunk:
        gt = load_gt(job.dataset, frame, job.settings.gt_pixels)
        yield index, frame, gt, {name: pred.load(frame, gt.shape) for name, pred in preds.items()}


def _prescale(job: Job, name: str, frame: str) -> float:
    factor = job.prescales.get(name, {}).get(frame, 1.0)
    return factor if factor > 0 and factor < float("inf") else 1.0


def score_chunk(task) -> tuple[dict, dict]:
    """Accumulators of one chunk for every predictor, and the prediction sizes that were resized."""
    chunk, fitted = task
    job = _STATE["job"]
    accumulators = {name: Accumulator(settings=job.settings, map_shape=job.map_shape) for name in job.predictions}
    for index, frame, gt, estimates in _frames(chunk):
        sequence = frame.split("/")[0]
        for name, est in estimates.items():
            fit = fitted.get(name, {}).get(sequence) if fitted else None
            accumulators[name].add(gt, est, job.fpv.get(frame), prescale=_prescale(job, name, frame), fitted=fit,
                                   name=frame, index=index)
    resized = {name: pred.resized_from for name, pred in _STATE["preds"].items() if pred.resized_from}
    return accumulators, resized


def fit_chunk(task) -> dict:
    """{name: {sequence: SequenceFit}} of one chunk: the sums (middle is None) or the low-bits
    histograms of the middle bins {name: {sequence: bins}}."""
    chunk, middle = task
    job = _STATE["job"]
    fits: dict = {name: {} for name in job.predictions}
    for _, frame, gt, estimates in _frames(chunk):
        sequence = frame.split("/")[0]
        for name, est in estimates.items():
            gt_, _, scored, window, limits = prepare_frame(gt, est, job.settings)
            fit = fits[name].setdefault(sequence, SequenceFit(job.settings.align))
            if middle is None:
                fit.add_sums(gt_, scored, window, limits)
            else:
                fit.add_low(gt_, scored, window, limits, middle[name].get(sequence, ()))
    return fits


def chunks(frames: list[str], workers: int) -> list[list[tuple[int, str]]]:
    size = max(1, min(MAX_CHUNK, -(-len(frames) // (4 * workers))))
    indexed = list(enumerate(frames))
    return [indexed[i:i + size] for i in range(0, len(indexed), size)]


def auto_workers(frames: int, requested: int | None = None) -> int:
    """requested, never more than one per FRAMES_PER_WORKER frames; by default (0 or None) the CPUs
    this process may use that other jobs leave idle (the 1-minute load average), at most 8 and one
    per DEFAULT_FRAMES_PER_WORKER frames: a small job or a busy machine scores in this process."""
    if requested:
        return max(1, min(requested, frames // FRAMES_PER_WORKER))
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    idle = int(cpus - os.getloadavg()[0] + 0.5) if hasattr(os, "getloadavg") else cpus
    return max(1, min(cpus, idle, 8, frames // DEFAULT_FRAMES_PER_WORKER))


def _timed(func, task):
    """func(task), the CPU seconds this worker spent on it and the worker's peak RSS (MB)."""
    start = time.process_time()
    result = func(task)
    return result, time.process_time() - start, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _context():
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload([__name__])
        return context
    return multiprocessing.get_context("spawn")


def _init_remote(job: Job) -> bool:
    """A Dask worker's setup (rdc.executor): the job's predictions opened once per worker process."""
    _init(job)
    return True


def _remote_chunk(_, unit):
    func, task = unit
    return _timed(func, task)


class Workers:
    """In-process (count 1), a pool of processes, or a Dask executor's workers (`executor`, from
    rdc.executor); map() yields results in task order."""

    def __init__(self, count: int, job: Job, executor=None):
        self.count, self.job, self.pool = count, job, None
        self.executor = executor if executor is not None and executor.kind == "dask" else None
        self.worker_cpu_s = 0.0  # CPU seconds of the workers' tasks (not their start-up)
        self.worker_rss_mb = 0.0  # the largest peak RSS of a worker

    def __enter__(self):
        if self.executor is not None:
            self.setup = Setup(_init_remote, (self.job,))
        elif self.count > 1:
            self.pool = ProcessPoolExecutor(self.count, _context(), initializer=_init, initargs=(self.job,))
        else:
            _init(self.job)
        return self

    def __exit__(self, exc_type, exc, tb):
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=exc_type is not None)
        _STATE.clear()

    def map(self, func, tasks):
        if self.executor is not None:
            for result in self.executor.map(_remote_chunk, [(func, task) for task in tasks], self.setup, ordered=True):
                yield self._timed_result(result)
            return
        if self.pool is None:
            yield from map(func, tasks)
            return
        pending = deque()
        try:
            for task in tasks:
                pending.append(self.pool.submit(_timed, func, task))
                if len(pending) >= 2 * self.count:
                    yield self._result(pending.popleft())
            while pending:
                yield self._result(pending.popleft())
        except BrokenProcessPool as exc:
            raise UserError(f"rdc eval: a worker process stopped ({exc}); rerun with --workers 1") from None


    def _result(self, future):
        return self._timed_result(future.result())

    def _timed_result(self, timed):
        result, cpu_s, rss_mb = timed
        self.worker_cpu_s += cpu_s
        self.worker_rss_mb = max(self.worker_rss_mb, rss_mb)
        return result


def fit_sequences(workers: Workers, frame_chunks: list) -> dict:
    """{name: {sequence: (mode, k, t)}}: the alignment fitted on each sequence's valid pairs."""
    fits = _merge_fits(workers.map(fit_chunk, [(chunk, None) for chunk in frame_chunks]))
    if workers.job.settings.align == "median":
        middle = {name: {seq: fit.middle_bins() for seq, fit in by_seq.items()} for name, by_seq in fits.items()}
        lows = _merge_fits(workers.map(fit_chunk, [(chunk, middle) for chunk in frame_chunks]))
        for name, by_seq in lows.items():
            for seq, fit in by_seq.items():
                fits[name][seq].low = fit.low
    return {name: {seq: fit.factors() for seq, fit in by_seq.items()} for name, by_seq in fits.items()}


def _merge_fits(results) -> dict:
    merged: dict = {}
    for fits in results:
        for name, by_seq in fits.items():
            for seq, fit in by_seq.items():
                target = merged.setdefault(name, {}).get(seq)
                if target is None:
                    merged[name][seq] = fit
                else:
                    target.merge(fit)
    return merged


class Sized:
    """An iterator with a length (for progress bars)."""

    def __init__(self, iterator, length: int):
        self.iterator, self.length = iterator, length

    def __len__(self):
        return self.length

    def __iter__(self):
        return iter(self.iterator)


def score(workers: Workers, frame_chunks: list, fitted: dict, progress=None) -> tuple[dict, dict]:
    """Merged accumulators {name: Accumulator} and {name: resized-from shape}."""
    job = workers.job
    merged = {name: Accumulator(settings=job.settings, map_shape=job.map_shape) for name in job.predictions}
    resized: dict = {}

    def completed():
        results = workers.map(score_chunk, [(chunk, fitted) for chunk in frame_chunks])
        for chunk, (accumulators, sizes) in zip(frame_chunks, results):
            for name, acc in accumulators.items():
                merged[name].merge(acc)
            resized.update(sizes)
            yield from (frame for _, frame in chunk)

    frames = Sized(completed(), sum(len(c) for c in frame_chunks))
    for _ in (progress(frames) if progress else frames):
        pass
    return merged, resized
