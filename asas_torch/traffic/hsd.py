"""High-slip detection (thesis appendix, figure 8-1).

After each update of a queue with ``N*`` samples, the newest ``M`` samples
are compared with the older ``N* - M`` by Welch's two-sample t-test
(unequal variances, one-sided: newer greater), for ``M = 2 .. N*/4``. The
first positive test puts the terrain in HSD mode. Decisions of ours, where
the thesis is silent (docs/traffic.md):

* a test is positive when ``p < alpha`` **and** the mean rises by at least
  ``min_increase`` (so ordinary noise, tested up to N/4 - 1 times per update,
  does not trip it);
* the window of the first positive test is widened over the older samples
  just before it that lie above the regular range (a burst's first sample
  never tests positive alone), up to N*/4;
* while in HSD mode, the queue's newest ``max(M, 4)`` HSD samples are tested
  against the regular queue of the same bin; HSD ends when they no longer
  differ and the newest sample is back in the regular range
  (``mean + 3 std`` of the regular queue, ``std`` at least 1 %);
* at the end, the trailing run of HSD-mode samples that lie in the regular
  range goes back to the regular model (in order); the burst is discarded.

:class:`HighSlipDetector` is the state machine: the HSD queues and each
terrain's :class:`HSDState`, updated sample by sample beside the model's
regular queues (which it is given, and changes only by the rules above).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from asas_torch.traffic.queues import QueueTensor

__all__ = ["HSDState", "HighSlipDetector", "welch_greater", "detect_window", "normal_cut"]


@dataclass
class HSDState:
    """HSD state of one terrain.

    Attributes:
        active: whether the terrain is in HSD mode.
        slope_bin: the bin whose queue triggered it.
        m: the window size ``M`` of the positive test.
        p_value: the p-value of the latest test.
        arrivals: HSD-mode samples in arrival order, ``(bin, slip, sinkage,
            roughness)``; the first ``m`` are those moved out of the queue.
        detections: how many times HSD was entered for this terrain.
    """

    active: bool = False
    slope_bin: int | None = None
    m: int = 0
    p_value: float | None = None
    arrivals: list[tuple[int, float, float, float]] = field(default_factory=list)
    detections: int = 0

    @property
    def samples(self) -> int:
        return len(self.arrivals)

    def copy(self) -> "HSDState":
        return HSDState(self.active, self.slope_bin, self.m, self.p_value, list(self.arrivals), self.detections)

    def as_dict(self) -> dict:
        return {
            "active": self.active,
            "slope_bin": self.slope_bin,
            "m": self.m,
            "p_value": self.p_value,
            "samples": self.samples,
            "detections": self.detections,
        }


def welch_greater(new: np.ndarray, old: np.ndarray) -> float:
    """One-sided Welch t-test p-value for ``mean(new) > mean(old)``.

    Uses ``scipy.stats.ttest_ind(equal_var=False, alternative='greater')``.
    Two constant samples give NaN from scipy; then the p-value is 0 if the
    new mean is higher and 1 otherwise.
    """
    if len(new) < 2 or len(old) < 2:
        return 1.0
    with warnings.catch_warnings():  # nearly constant samples: scipy warns, we handle NaN below
        warnings.simplefilter("ignore", RuntimeWarning)
        p = float(stats.ttest_ind(new, old, equal_var=False, alternative="greater").pvalue)
    if math.isnan(p):
        return 0.0 if float(np.mean(new)) > float(np.mean(old)) else 1.0
    return p


def detect_window(slip: np.ndarray, alpha: float, min_increase: float) -> tuple[int, float] | None:
    """The detection loop over one queue (oldest first).

    Returns:
        ``(M, p)`` of the first positive test for ``M = 2 .. N*/4`` (widened
        over the burst's start), or None.
    """
    n_star = len(slip)
    top = n_star // 4
    for m in range(2, top + 1):
        new, old = slip[-m:], slip[:-m]
        if float(new.mean() - old.mean()) < min_increase:
            continue
        p = welch_greater(new, old)
        if p < alpha:
            # The burst may have begun before the newest m samples (the
            # first high sample alone never tests positive): take in the
            # older samples that lie above the regular range as well.
            while m < top and slip[-(m + 1)] > normal_cut(slip[: -(m + 1)], np.inf):
                m += 1
            return m, p
    return None


def normal_cut(regular: np.ndarray, slip_threshold: float) -> float:
    """Upper edge of the regular range of one queue: mean + 3 std (std at
    least 1 %); the slip threshold when the queue has fewer than 2 samples."""
    if len(regular) < 2:
        return slip_threshold
    return float(regular.mean() + 3.0 * max(float(regular.std(ddof=1)), 0.01))


Sample = tuple[float, float, float]


class HighSlipDetector:
    """High-slip detection for every terrain (the appendix's state machine).

    Args:
        n_terrains: number of terrain types.
        queue_size: N (the HSD queues have the regular queues' shape).
        alpha, min_increase: the positive test (module docstring).
        slip_threshold: the regular range of a queue with fewer than 2 samples.

    Attributes:
        queues: the HSD-mode samples, per terrain and bin.
        states: one :class:`HSDState` per terrain.
    """

    def __init__(self, n_terrains: int, queue_size: int, alpha: float, min_increase: float, slip_threshold: float):
        self.queues = QueueTensor(n_terrains, queue_size)
        self.states = [HSDState() for _ in range(n_terrains)]
        self.alpha, self.min_increase = float(alpha), float(min_increase)
        self.slip_threshold = float(slip_threshold)

    def active(self) -> list[int]:
        """The terrains in HSD mode."""
        return [t for t, st in enumerate(self.states) if st.active]

    def add(self, regular: QueueTensor, t: int, b: int, sample: Sample) -> None:
        """Take one sample of terrain ``t`` in bin ``b``: into the regular
        queue (and test it) outside HSD mode, into the HSD queue in it."""
        st = self.states[t]
        if not st.active:
            regular.push_one(t, b, sample)
            found = detect_window(regular.slip_window(t, b), self.alpha, self.min_increase)
            if found is None:
                return
            m, p = found
            moved = regular.pop_newest(t, b, m)
            st.active, st.slope_bin, st.m, st.p_value = True, b, m, p
            st.detections += 1
            st.arrivals = []
            for j in range(moved.shape[1]):
                taken = tuple(float(v) for v in moved[:, j])
                st.arrivals.append((b, *taken))
                self.queues.push_one(t, b, taken)
            return
        self.queues.push_one(t, b, sample)
        st.arrivals.append((b, *sample))
        reg = regular.slip_window(t, b)
        new = self.queues.slip_window(t, b, max(st.m, 4))
        if len(reg) < 2 or len(new) < 2:
            return  # nothing to compare with here: stay in HSD mode
        p = welch_greater(new, reg)
        st.p_value = p
        differ = p < self.alpha and float(new.mean() - reg.mean()) >= self.min_increase
        if not differ and sample[0] <= normal_cut(reg, self.slip_threshold):
            self.end(regular, t, keep_tail=True)

    def end(self, regular: QueueTensor, t: int, keep_tail: bool) -> None:
        """End HSD mode of ``t``; with ``keep_tail`` the trailing run of
        samples in the regular range goes back to the regular queues."""
        st = self.states[t]
        tail: list[tuple[int, float, float, float]] = []
        if keep_tail:
            cuts: dict[int, float] = {}
            for arrival in reversed(st.arrivals[st.m :]):
                b = arrival[0]
                if b not in cuts:
                    cuts[b] = normal_cut(regular.slip_window(t, b), self.slip_threshold)
                if arrival[1] > cuts[b]:
                    break
                tail.append(arrival)
            tail.reverse()
        for b, s, k, r in tail:
            regular.push_one(t, b, (s, k, r))
        self._reset(t)

    def accept(self, regular: QueueTensor, t: int) -> int:
        """An expert accepts the high slips: every HSD sample of ``t`` goes
        into the regular queues in arrival order. Returns how many."""
        st = self.states[t]
        for b, s, k, r in st.arrivals:
            regular.push_one(t, b, (s, k, r))
        self._reset(t)
        return st.samples

    def discard(self, regular: QueueTensor, t: int) -> int:
        """An expert discards the HSD samples of ``t``. Returns how many."""
        n = self.states[t].samples
        self.end(regular, t, keep_tail=False)
        return n

    def _reset(self, t: int) -> None:
        self.queues.clear_terrain(t)
        self.states[t] = HSDState(detections=self.states[t].detections)

    def restore(self, t: int, state: HSDState) -> None:
        """Set terrain ``t``'s state (and its HSD queues, from the arrivals)."""
        self.queues.clear_terrain(t)
        self.states[t] = state.copy()
        for b, s, k, r in state.arrivals:
            self.queues.push_one(t, b, (s, k, r))

    def add_terrain(self) -> None:
        self.queues.add_terrain()
        self.states.append(HSDState())

    def resize(self, queue_size: int) -> None:
        self.queues.resize(queue_size)
