"""Deterministic sample order and batches: the data position is the step, so a resumed run sees the same data.

Sample ``k`` of a run (``k = step * batch_size + j``) is item ``order(epoch)[k % N]`` of epoch ``k // N``, where the
order of each epoch is a permutation drawn from ``(seed, epoch)``. Nothing about the data stream needs saving in a
checkpoint beyond the step; augmentations draw from an RNG seeded by ``(seed, step, j)``.
"""

from __future__ import annotations

import queue
import threading
import time
from functools import lru_cache
from typing import Callable, Iterator, Sequence

import numpy as np
import torch

from tasks.errors import DataError
from tasks.sample import FlowDataset, FlowSample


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

    ``wait_s`` accumulates the time the consumer spent blocked (the student's input ``wait_fraction``).
    """

    def __init__(self, make_batch: Callable[[int], dict], start: int, stop: int, *, depth: int = 2):
        self._make = make_batch
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self.wait_s = 0.0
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
            self.wait_s += time.perf_counter() - t0
            if item is _END:
                return
            step, batch, exc = item
            if exc is not None:
                raise exc
            yield step, batch

    def close(self) -> None:
        """Stop the background thread."""
        self._stop.set()
        self._thread.join(timeout=5)
