"""Deterministic sample order and batches: the data position is the step, so a resumed run sees the same data.

Sample ``k`` of a run (``k = step * batch_size + j``) is item ``order(epoch)[k % N]`` of epoch ``k // N``, where the
order of each epoch is a permutation drawn from ``(seed, epoch)``. Nothing about the data stream needs saving in a
checkpoint beyond the step; augmentations draw from an RNG seeded by ``(seed, step, j)``.

Batches are built ahead of the step (:func:`batch_loader`): by a background thread of the training process
(``loader_workers = 0``), or by that many worker processes (a torch ``DataLoader`` over the steps, each worker
building whole batches, delivered in step order). Since a batch is a function of its step only, the batches are
the same with any number of workers, and resume stays bitwise.
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import threading
import time
from functools import lru_cache
from typing import Callable, Iterator, Sequence

import numpy as np
import torch

from distillflow.tasks.errors import DataError
from distillflow.tasks.sample import FlowDataset, FlowSample


class ConcatPairs(FlowDataset):
    """Several datasets seen as one list of pairs (each keeps its ids)."""

    def __init__(self, datasets: Sequence[FlowDataset]):
        if not datasets:
            raise DataError("no training data: give at least one dataset SPEC (--data synthetic, --data frames:DIR)")
        for ds in datasets:
            if len(ds) == 0:
                raise DataError(f"dataset {ds.name or ds!r} has no image pairs; check the path and its layout")
        self.datasets = list(datasets)
        self.offsets = np.cumsum([0] + [len(d) for d in self.datasets])
        self.name = " + ".join(d.name for d in self.datasets)
        self.labelled = all(d.labelled for d in self.datasets)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """(dataset number, index inside it) of a global index."""
        if not 0 <= index < len(self):
            raise IndexError(index)
        d = int(np.searchsorted(self.offsets, index, side="right") - 1)
        return d, int(index - self.offsets[d])

    def __getitem__(self, index: int) -> FlowSample:
        d, i = self.locate(index)
        return self.datasets[d][i]

    def images(self, index: int) -> FlowSample:
        d, i = self.locate(index)
        return self.datasets[d].images(i)

    def sample_ids(self) -> list[str]:
        return [sid for d in self.datasets for sid in d.sample_ids()]


_END = ("end", None, None)


@lru_cache(maxsize=8)
def _epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    return np.random.default_rng([seed, epoch, 7919]).permutation(n)


def epoch_order(n: int, *, seed: int, epoch: int) -> np.ndarray:
    """The permutation of ``range(n)`` used in ``epoch``."""
    return _epoch_order(n, seed, epoch)


def sample_indices(step: int, *, batch_size: int, n: int, seed: int) -> list[int]:
    """Dataset indices of the batch at ``step``."""
    out = []
    for j in range(batch_size):
        k = step * batch_size + j
        out.append(int(epoch_order(n, seed=seed, epoch=k // n)[k % n]))
    return out


def item_rng(*, seed: int, step: int, slot: int) -> np.random.Generator:
    """The augmentation RNG of one batch slot."""
    return np.random.default_rng([seed, step, slot, 104729])


def collate(items: list[dict]) -> dict[str, torch.Tensor]:
    """Stack dicts of H×W×C / H×W numpy arrays into B×C×H×W float tensors (keys must agree)."""
    keys = items[0].keys()
    out = {}
    for key in keys:
        arrays = [np.asarray(it[key]) for it in items]
        shapes = {a.shape for a in arrays}
        if len(shapes) != 1:
            raise ValueError(f"cannot batch {key!r}: samples have shapes {sorted(shapes)}; crop to one size first")
        stacked = np.stack(arrays).astype(np.float32, copy=False)
        tensor = torch.from_numpy(np.ascontiguousarray(stacked))
        out[key] = tensor.permute(0, 3, 1, 2) if tensor.ndim == 4 else tensor[:, None]
    return out


class Prefetcher:
    """Builds the batches of steps ``start..stop-1`` in a background thread, ``depth`` ahead of the consumer.

    ``wait_s`` accumulates the time the consumer spent blocked (the student's input ``wait_fraction``),
    ``wait_first_s`` the part of it spent on the first batch (filling the pipeline).
    """

    def __init__(self, make_batch: Callable[[int], dict], start: int, stop: int, *, depth: int = 2):
        self._make = make_batch
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self.wait_s = self.wait_first_s = 0.0
        self._thread = threading.Thread(target=self._run, args=(start, stop), daemon=True)
        self._thread.start()

    def _put(self, item: tuple) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self, start: int, stop: int) -> None:
        for step in range(start, stop):
            if self._stop.is_set():
                return
            try:
                item = (step, self._make(step), None)
            except BaseException as exc:  # handed to the consumer, raised there
                self._put((step, None, exc))
                return
            if not self._put(item):
                return
        self._put(_END)

    def __iter__(self) -> Iterator[tuple[int, dict]]:
        while True:
            t0 = time.perf_counter()
            item = self._queue.get()
            self._waited(time.perf_counter() - t0)
            if item is _END:
                return
            step, batch, exc = item
            if exc is not None:
                raise exc
            yield step, batch

    def _waited(self, seconds: float) -> None:
        """Count a wait (the first one also as ``wait_first_s``)."""
        if self.wait_s == 0.0 and self.wait_first_s == 0.0:
            self.wait_first_s = seconds
        self.wait_s += seconds

    def close(self) -> None:
        """Stop the background thread."""
        self._stop.set()
        self._thread.join(timeout=5)


class _StepBatches(torch.utils.data.Dataset):
    """Item i is the batch of step ``start + i`` (or the exception building it raised, re-raised by the consumer
    as it was)."""

    def __init__(self, make_batch: Callable[[int], dict], start: int, stop: int):
        self.make, self.start, self.stop = make_batch, start, stop

    def __len__(self) -> int:
        return self.stop - self.start

    def __getitem__(self, i: int) -> tuple[dict | None, BaseException | None]:
        try:
            return self.make(self.start + i), None
        except Exception as exc:  # noqa: BLE001 - handed to the consumer, raised there with its own type and text
            return None, exc


def _worker_init(_: int) -> None:
    """One thread per worker process: the workers are the parallelism."""
    import cv2

    torch.set_num_threads(1)
    cv2.setNumThreads(1)


#: what the fork server imports once, so that every worker it forks starts at once
_PRELOAD = ["numpy", "cv2", "torch", "distillflow.tasks.stages"]


def _worker_context() -> multiprocessing.context.BaseContext:
    """Workers come from a fork server (a clean process that only imported the libraries), not from a fork of
    the training process: OpenCV's and OpenMP's thread pools do not survive a fork (a forked worker deadlocks in
    cv2.setNumThreads). Spawn where there is no fork server."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(_PRELOAD)
    return context


class WorkerLoader:
    """Builds the batches of steps ``start..stop-1`` in ``workers`` processes (torch DataLoader), ``depth``
    batches ahead per worker, in step order. ``wait_s`` / ``wait_first_s`` as :class:`Prefetcher`'s."""

    _waited = Prefetcher._waited

    def __init__(self, make_batch: Callable[[int], dict], start: int, stop: int, *, workers: int, depth: int = 2,
                 pin_memory: bool = False):
        if workers < 1:
            raise ValueError(f"WorkerLoader needs at least 1 worker, got {workers}")
        context = _worker_context()
        self.start = start
        self.wait_s = self.wait_first_s = 0.0
        # its own generator: creating the workers draws a seed from it, never from the training's torch RNG
        self._loader = torch.utils.data.DataLoader(
            _StepBatches(make_batch, start, stop), batch_size=None, shuffle=False, num_workers=workers,
            prefetch_factor=depth, worker_init_fn=_worker_init, multiprocessing_context=context,
            pin_memory=pin_memory, generator=torch.Generator().manual_seed(0))
        self._iter = None

    def __iter__(self) -> Iterator[tuple[int, dict]]:
        self._iter = iter(self._loader)
        step = self.start
        while True:
            t0 = time.perf_counter()
            try:
                batch, exc = next(self._iter)
            except StopIteration:
                return
            finally:
                self._waited(time.perf_counter() - t0)
            if exc is not None:
                raise exc
            yield step, batch
            step += 1

    def close(self) -> None:
        """Stop the worker processes."""
        it, self._iter = self._iter, None
        if it is not None and hasattr(it, "_shutdown_workers"):
            it._shutdown_workers()


def default_loader_workers(*, configured: int, device_type: str, num_cpus: float) -> int:
    """Worker processes of a stage: ``configured`` when ≥ 0; auto (−1): 0 on CPU (the step itself uses the
    cores; a background thread overlaps the batch), on a GPU the actor's CPUs but one, at most the visible ones."""
    if configured >= 0:
        return configured
    if device_type != "cuda":
        return 0
    visible = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(int(num_cpus) - 1, visible - 1))


def batch_loader(make_batch: Callable[[int], dict], start: int, stop: int, *, workers: int, depth: int = 2,
                 pin_memory: bool = False) -> "Prefetcher | WorkerLoader":
    """The batches of steps ``start..stop-1``, built ahead: in a thread (``workers`` = 0) or in worker processes."""
    if workers <= 0:
        return Prefetcher(make_batch, start, stop, depth=depth)
    return WorkerLoader(make_batch, start, stop, workers=workers, depth=depth, pin_memory=pin_memory)
