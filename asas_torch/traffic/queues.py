"""The correlated data model: a tensor of FIFO ring buffers (thesis 4.3.1).

``values[terrain, slope_bin, metric, slot]`` holds the samples; ``head`` is
the slot the next sample goes to and ``count`` how many slots are filled. The
active queue of a bin is its newest ``min(count, N)`` samples. The buffer has
``spare`` slots more than ``N``: the samples pushed out of the active window
most recently stay behind it, so that when high-slip detection takes the
newest M samples out of a queue (appendix) the queue is again what it was
before those samples came. Statistics only ever see the active window.
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["METRICS", "N_BINS", "QueueTensor", "spare_for"]

#: The metrics of a sample, in storage order.
METRICS = ("slip", "sinkage", "roughness")
#: Slope bins 0..45 (floored pitch).
N_BINS = 46


def spare_for(queue_size: int) -> int:
    """Slots kept behind the active window: the largest HSD window, N/4."""
    return max(1, math.ceil(queue_size / 4))


class QueueTensor:
    """FIFO ring buffers ``[terrain, bin, metric, slot]`` with vectorised push.

    Args:
        n_terrains: number of terrain types.
        queue_size: N, the active queue length.

    Example:
        >>> q = QueueTensor(1, 3)
        >>> q.push(torch.tensor([0, 0, 0, 0]), torch.tensor([5, 5, 5, 5]),
        ...        torch.tensor([[.1, 0, 0], [.2, 0, 0], [.3, 0, 0], [.4, 0, 0]], dtype=torch.float64))
        >>> q.window(0, 5)[0].tolist()
        [0.2, 0.3, 0.4]
    """

    def __init__(self, n_terrains: int, queue_size: int):
        self.queue_size = int(queue_size)
        self.capacity = self.queue_size + spare_for(self.queue_size)
        self.values = torch.zeros(n_terrains, N_BINS, len(METRICS), self.capacity, dtype=torch.float64)
        self.head = torch.zeros(n_terrains, N_BINS, dtype=torch.long)
        self.count = torch.zeros(n_terrains, N_BINS, dtype=torch.long)

    # ------------------------------------------------------------------ shape
    @property
    def n_terrains(self) -> int:
        return self.values.shape[0]

    def add_terrain(self) -> None:
        """Append an empty terrain row."""
        t, b, m, c = self.values.shape
        self.values = torch.cat([self.values, torch.zeros(1, b, m, c, dtype=self.values.dtype)])
        self.head = torch.cat([self.head, torch.zeros(1, b, dtype=torch.long)])
        self.count = torch.cat([self.count, torch.zeros(1, b, dtype=torch.long)])

    # ------------------------------------------------------------------ access
    def active_count(self) -> torch.Tensor:
        """Samples in each active queue, ``[terrain, bin]``."""
        return self.count.clamp(max=self.queue_size)

    def ages(self) -> torch.Tensor:
        """Age of every slot (0 = newest), ``[terrain, bin, slot]``."""
        slots = torch.arange(self.capacity)
        return (self.head.unsqueeze(-1) - 1 - slots) % self.capacity

    def arrays(self, terrains: list[int] | None = None) -> tuple:
        """Numpy views ``(values, ages, active_count)`` of some terrains
        (all by default), for the statistics (no copy of the values when all
        terrains are asked for)."""
        values, head, count = self.values.numpy(), self.head.numpy(), self.count.numpy()
        if terrains is not None and len(terrains) != values.shape[0]:
            values, head, count = values[terrains], head[terrains], count[terrains]
        ages = (head[..., None] - 1 - np.arange(self.capacity)) % self.capacity
        return values, ages, np.minimum(count, self.queue_size)

    def window_mask(self, size: torch.Tensor | None = None) -> torch.Tensor:
        """True for the slots of the newest ``size`` (default: the active
        count) samples of each queue, ``[terrain, bin, slot]``."""
        size = self.active_count() if size is None else size
        return self.ages() < size.unsqueeze(-1)

    def window(self, terrain: int, slope_bin: int, size: int | None = None) -> torch.Tensor:
        """The newest ``size`` samples of one queue, oldest first, ``[metric, n]``."""
        n = int(self.count[terrain, slope_bin].clamp(max=self.queue_size)) if size is None else int(size)
        n = min(n, int(self.count[terrain, slope_bin]))
        head = int(self.head[terrain, slope_bin])
        idx = (head - n + torch.arange(n)) % self.capacity
        return self.values[terrain, slope_bin][:, idx]

    # ------------------------------------------------------------------ update
    def push(self, terrain: torch.Tensor, slope_bin: torch.Tensor, samples: torch.Tensor) -> None:
        """Append samples in order (vectorised FIFO).

        Args:
            terrain: ``(S,)`` long terrain indices.
            slope_bin: ``(S,)`` long bins 0..45.
            samples: ``(S, 3)`` float64 metrics, in arrival order.
        """
        if terrain.numel() == 0:
            return
        key = terrain * N_BINS + slope_bin
        # Rank of each sample within its queue, in arrival order (stable sort).
        order = torch.sort(key, stable=True).indices
        skey = key[order]
        first = torch.ones_like(skey, dtype=torch.bool)
        first[1:] = skey[1:] != skey[:-1]
        start = torch.cummax(torch.where(first, torch.arange(skey.numel()), 0), 0).values
        rank_sorted = torch.arange(skey.numel()) - start
        rank = torch.empty_like(rank_sorted)
        rank[order] = rank_sorted
        per_queue = torch.bincount(key, minlength=self.n_terrains * N_BINS).view(self.n_terrains, N_BINS)
        total = per_queue[terrain, slope_bin]
        # Only the newest `capacity` samples of a queue survive this batch;
        # dropping the rest keeps the scatter free of duplicate slots.
        keep = rank >= total - self.capacity
        t, b, r, s = terrain[keep], slope_bin[keep], rank[keep], samples[keep]
        slot = (self.head[t, b] + r) % self.capacity
        self.values[t, b, :, slot] = s.to(self.values.dtype)
        self.head = (self.head + per_queue) % self.capacity
        self.count = (self.count + per_queue).clamp(max=self.capacity)

    def push_one(self, terrain: int, slope_bin: int, sample: tuple[float, float, float]) -> None:
        """Append one sample ``(slip, sinkage, roughness)`` to one queue (the
        per-sample path of high-slip detection: numpy views, no torch
        dispatch per call)."""
        head, count = self.head.numpy(), self.count.numpy()
        h = int(head[terrain, slope_bin])
        self.values.numpy()[terrain, slope_bin, :, h] = sample
        head[terrain, slope_bin] = (h + 1) % self.capacity
        count[terrain, slope_bin] = min(int(count[terrain, slope_bin]) + 1, self.capacity)

    def slip_window(self, terrain: int, slope_bin: int, size: int | None = None) -> np.ndarray:
        """The slips of :meth:`window`, oldest first, as a numpy view."""
        return self.window(terrain, slope_bin, size)[0].numpy()

    def pop_newest(self, terrain: int, slope_bin: int, m: int) -> torch.Tensor:
        """Take the newest ``m`` samples out of one queue; returns them oldest
        first, ``[metric, m]``. The spare slots behind the window come back."""
        out = self.window(terrain, slope_bin, m).clone()
        m = out.shape[1]
        self.head[terrain, slope_bin] = (self.head[terrain, slope_bin] - m) % self.capacity
        self.count[terrain, slope_bin] -= m
        return out

    def clear_terrain(self, terrain: int) -> None:
        self.values[terrain] = 0.0
        self.head[terrain] = 0
        self.count[terrain] = 0

    def resize(self, queue_size: int) -> None:
        """Change N, keeping the newest samples of every queue (in order)."""
        new = QueueTensor(self.n_terrains, queue_size)
        # Only the active window carries over: samples already pushed out of
        # it (the HSD spare) must not come back when N grows.
        keep = self.active_count().clamp(max=new.capacity)
        ages = self.ages()  # [T, B, C]
        # New slot of an old sample of age a: keep - 1 - a (oldest kept at 0).
        valid = ages < keep.unsqueeze(-1)
        t, b, c = torch.nonzero(valid, as_tuple=True)
        new_slot = keep[t, b] - 1 - ages[t, b, c]
        new.values[t, b, :, new_slot] = self.values[t, b, :, c]
        new.count = keep.clone()
        new.head = keep % new.capacity
        self.queue_size, self.capacity = new.queue_size, new.capacity
        self.values, self.head, self.count = new.values, new.head, new.count

    def export_windows(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The active queues as ``(values, counts)``: ``values[terrain, bin,
        metric, j]`` the ``j``-th oldest sample of the window (``j <
        counts[terrain, bin]``, zeros after it), ``(T, 46, 3, N)`` float64, and
        ``counts`` ``(T, 46)`` int64 (a copy; :meth:`load_windows` inverts it)."""
        values, ages, count = self.arrays()
        # Slot of the j-th oldest of the newest `count` samples: age count - 1 - j.
        want = count[..., None] - 1 - np.arange(self.queue_size)
        slot = (self.head.numpy()[..., None] - 1 - want) % self.capacity
        out = np.take_along_axis(values, slot[:, :, None, :], axis=-1)
        out[np.broadcast_to((want < 0)[:, :, None, :], out.shape)] = 0.0
        return torch.from_numpy(np.ascontiguousarray(out)), torch.from_numpy(count.astype(np.int64))

    def load_windows(self, values: torch.Tensor, counts: torch.Tensor) -> None:
        """Set every queue from :meth:`export_windows`'s ``(values, counts)``
        (``counts`` at most N; the spare slots start empty)."""
        n = values.shape[-1]
        self.values.zero_()
        self.values[..., : min(n, self.capacity)] = values[..., : self.capacity].to(self.values.dtype)
        self.count = counts.to(torch.long).clone()
        self.head = self.count % self.capacity

    def load_window(self, terrain: int, slope_bin: int, samples: torch.Tensor) -> None:
        """Set one queue to ``samples`` (``[metric, n]``, oldest first)."""
        n = samples.shape[1]
        if n > self.capacity:
            samples, n = samples[:, -self.capacity :], self.capacity
        self.values[terrain, slope_bin] = 0.0
        self.values[terrain, slope_bin, :, :n] = samples.to(self.values.dtype)
        self.count[terrain, slope_bin] = n
        self.head[terrain, slope_bin] = n % self.capacity
