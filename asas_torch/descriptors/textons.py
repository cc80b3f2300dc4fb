"""MR8 Textons: maximum-response filter bank, k-means texton dictionary,
nearest-texton histogram.

References:
    Thesis 3.2.3; Varma & Zisserman, IJCV 62 (2005) (the MR8 bank).
"""

from __future__ import annotations

import torch

from asas_torch.kernels import fused_cpu

from ._base import Descriptor
from ._checks import NotFittedError, check_cells, check_option, check_scales
from .batching import batch_size, memory_batches
from .filters import (MR8_SUPPORT, FFTBank, correlate_direct, correlate_fft, correlate_fft_packed, fft_bank_for,
                      fft_size, fft_work, mr8_bank)
from .mirror_fft import MirrorBank, correlate_mirror_packed, mirror_period_size
from .mirror_parity import ParityBank, parity_components, parity_work

__all__ = ["MR8", "mr8_responses", "TextonDictionary", "Textons", "texton_histogram"]

_FFT_BUDGET = 6 * 2**20  # measured: 6-8 MB (4-5 cells of 50x50) beat 12 MB and up by ~10%
#: The fused CPU path, per thread: products of about 2 cells of 50x50 (1.5
#: MB each), in two buffers reused across sub-batches (measured 1.3x faster
#: per cell, one thread, than fresh 4-cell blocks; 1 cell 1.2x, 4 cells 1.0x).
_FUSED_BUDGET = 3 * 2**20
#: The parity path (:mod:`.mirror_parity`) up to this many pixels a side:
#: its GEMMs grow as ``h w (h + w)``, the FFT's work as ``h w log(h w)``.
#: Measured on one thread (AMD EPYC, docs/descriptors.md): 50 px 3x faster
#: than the mirror FFT, 75 px 1.6x, 100 px about equal.
PARITY_MAX_SIDE = 96
#: The parity path's sub-batches, per thread: its three buffers for about 7
#: cells of 50x50. Measured on 2 threads (2,048 cells, best of 3): 3 MB
#: 2,247-2,321 cells/s, 8 MB 2,692-2,846, 12-32 MB 2,643-2,961 (the
#: GEMMs split over the threads gain from larger batches).
_PARITY_BUDGET = 8 * 2**20
#: The fused paths, by name (:meth:`MR8.fused_path`).
FILTERINGS = ("auto", "parity", "mirror", "padded")
#: The torch path (other devices, autograd) keeps all responses and
#: distances of a sub-batch: about 130 cells of 50x50 in float32.
_TORCH_BUDGET = 256 * 2**20


class MR8:
    """The MR8 bank and its spectra: ``(B, 1, h, w)`` cells -> ``(B, 8, h, w)``.

    Responses, in the thesis's order (3.2.3): Gaussian, LoG, the maximum over
    orientations of ``|edge|`` at each scale, then of ``|bar|`` at each scale.
    Taking absolute values makes an edge and the same edge turned by 180 deg
    (which flips the sign of an odd filter) give the same response.
    """

    def __init__(self, scales=(1.0, 2.0, 4.0), n_orientations: int = 6, support: int = MR8_SUPPORT):
        self.scales = check_scales(scales, "textons_scales")
        self.n_orientations = n_orientations
        self.support = support
        self.kernels = mr8_bank(self.scales, n_orientations, support)
        self.radius = support // 2
        self._fft = {}
        self._mirror = {}
        self._parity = {}
        self._weight = {}

    def weight(self, device, dtype) -> torch.Tensor:
        """The bank as a ``(38, 1, k, k)`` conv weight on ``device`` (built once per device and dtype)."""
        key = (torch.device(device), dtype)
        if key not in self._weight:
            self._weight[key] = torch.from_numpy(self.kernels[:, None]).to(key[0], dtype)
        return self._weight[key]

    def bank(self, h: int, w: int) -> FFTBank:
        return fft_bank_for(self._fft, self.kernels, self.radius, h, w)

    def mirror_groups(self) -> list[tuple[list[int], list[int]]]:
        """The bank's real transforms over the mirror period
        (:class:`~asas_torch.descriptors.mirror_fft.MirrorBank`), per scale:
        the edge and bar at angle ``a`` summed, read also as the two at
        ``pi - a`` (their mirror images); the edge and bar at 0 and the edge
        at 90 deg summed (odd in rows, even in both, odd in columns: each
        is read from the transform's views); the bar at 90 deg; then the
        Gaussian and the LoG alone. Six orientations: 14 real transforms."""
        s, n = len(self.scales), self.n_orientations

        def pair(scale, j):
            return [scale * n + j, (s + scale) * n + j]  # the edge and the bar

        groups = []
        for scale in range(s):
            groups += [(pair(scale, j), pair(scale, n - j)) for j in range(1, (n + 1) // 2)]
            if n % 2:
                groups.append((pair(scale, 0), []))
            else:
                groups += [(pair(scale, 0) + pair(scale, n // 2)[:1], []), (pair(scale, n // 2)[1:], [])]
        return groups + [([2 * s * n], []), ([2 * s * n + 1], [])]

    def mirror_bank(self, h: int, w: int) -> MirrorBank | None:
        """The :class:`MirrorBank` for ``h x w`` cells, or ``None`` where the
        padded :meth:`bank` needs fewer FFT points (large cells: the mirror
        period grows as ``2 h``, the padded size as ``h + support``)."""
        if (h, w) not in self._mirror:
            size, groups = mirror_period_size(h, w), self.mirror_groups()
            points = (len(groups) + 1) // 2 * size[0] * size[1]  # two real transforms per complex one
            padded = (len(self.kernels) + 1) // 2 * fft_size(h + 2 * self.radius) * fft_size(w + 2 * self.radius)
            cheaper = points <= padded and min(size) >= self.support
            self._mirror[(h, w)] = MirrorBank(self.kernels, groups, size) if cheaper else None
        return self._mirror[(h, w)]

    def parity_bank(self, h: int, w: int) -> ParityBank | None:
        """The :class:`~asas_torch.descriptors.mirror_parity.ParityBank` for
        ``h x w`` cells, or ``None`` where the kernels do not fit in the
        mirror period (cells under ``support / 2 + 1`` pixels a side)."""
        if (h, w) not in self._parity:
            fits = 2 * (min(h, w) - 1) >= self.support
            self._parity[(h, w)] = ParityBank(self.kernels, h, w) if fits else None
        return self._parity[(h, w)]

    def fused_path(self, h: int, w: int, filtering: str = "auto") -> tuple[str, object]:
        """The fused CPU path's filtering for ``h x w`` cells, and its bank:
        ``("parity", ParityBank)``, ``("mirror", MirrorBank)`` or ``("padded",
        FFTBank)``. ``"auto"``: the parity parts up to :data:`PARITY_MAX_SIDE`
        pixels a side, then the mirror FFT where it needs fewer FFT points
        than the padded one; a named path falls back the same way where it
        does not apply (kernels larger than the mirror period)."""
        check_option("filtering", filtering, FILTERINGS)
        if filtering == "parity" or (filtering == "auto" and max(h, w) <= PARITY_MAX_SIDE):
            bank = self.parity_bank(h, w)
            if bank is not None:
                return "parity", bank
        if filtering != "padded":
            bank = self.mirror_bank(h, w)
            if bank is not None:
                return "mirror", bank
        return "padded", self.bank(h, w)

    def reduce(self, resp: torch.Tensor) -> torch.Tensor:
        """``(B, 2 S n + 2, h, w)`` raw responses -> ``(B, 2 + 2 S, h, w)``."""
        s, n = len(self.scales), self.n_orientations
        b, _, h, w = resp.shape
        oriented = resp[:, : 2 * s * n].abs().reshape(b, 2 * s, n, h, w).amax(2)
        return torch.cat([resp[:, 2 * s * n :], oriented], 1)

    def __call__(self, cells: torch.Tensor, conv: str = "auto") -> torch.Tensor:
        return mr8_responses(cells, self, conv)


def mr8_responses(cells: torch.Tensor, bank: MR8, conv: str = "auto") -> torch.Tensor:
    """MR8 responses of mirror-padded cells, ``(B, 1, h, w) -> (B, 8, h, w)``.

    ``conv="auto"`` uses the FFT (the 49x49 kernels are 5x slower as direct
    conv2d); ``"direct"`` is kept for checking.
    """
    check_option("conv", conv, ("auto", "fft", "direct"))
    h, w = cells.shape[-2:]
    if conv == "direct":
        return bank.reduce(correlate_direct(cells, bank.weight(cells.device, cells.dtype)))
    fb = bank.bank(h, w)
    parts = []
    for sl in memory_batches(cells.shape[0], fb.bytes_per_cell(), _FFT_BUDGET):  # sub-batches, not single cells
        parts.append(bank.reduce(correlate_fft(cells[sl], fb)))
    return torch.cat(parts).to(cells.dtype)


class TextonDictionary:
    """k-means (Lloyd, k-means++ start) in torch; the textons are its centres.

    Args:
        n_textons: k (32).
        max_iter: Lloyd iterations at most.
        tol: stop when no centre moves more than ``tol`` (squared distance).
        seed: seeds the k-means++ start.

    Attributes:
        centers_: ``(k, D)`` texton vectors (after ``fit``).
        inertia_: sum of squared distances to the nearest centre.
        n_iter_: Lloyd iterations run.

    Example:
        >>> d = TextonDictionary(4, seed=0).fit(torch.randn(500, 8))
        >>> d.centers_.shape
        torch.Size([4, 8])
    """

    def __init__(self, n_textons: int = 32, max_iter: int = 100, tol: float = 1e-10, seed: int = 0):
        if not isinstance(n_textons, int) or n_textons < 1:
            raise ValueError(f"n_textons: expected a positive integer, got {n_textons!r}")
        self.n_textons, self.max_iter, self.tol, self.seed = n_textons, max_iter, tol, seed

    @staticmethod
    def _sqdist(x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return (x.pow(2).sum(1, keepdim=True) - 2 * x @ c.T + c.pow(2).sum(1)).clamp_min_(0)

    def fit(self, x: torch.Tensor) -> "TextonDictionary":
        x = x.to(torch.float64)
        n = x.shape[0]
        if n < self.n_textons:
            raise ValueError(f"TextonDictionary.fit: {n} samples for {self.n_textons} textons; need at least as many")
        gen = torch.Generator().manual_seed(int(self.seed))
        centers = x[torch.randint(n, (1,), generator=gen).to(x.device)]
        closest = self._sqdist(x, centers)[:, 0]
        for _ in range(1, self.n_textons):  # k-means++: k draws, each vectorised over all samples
            weights = closest if float(closest.sum()) > 0 else torch.ones_like(closest)
            # Draw proportional to D^2 by inverting the cumulative sum
            # (torch.multinomial is limited to 2^24 categories).
            cum = torch.cumsum(weights, 0)
            draw = torch.rand(1, generator=gen, dtype=cum.dtype).to(cum.device)
            pick = torch.searchsorted(cum, draw * cum[-1]).clamp_(max=n - 1)
            nxt = x[pick]
            centers = torch.cat([centers, nxt])
            closest = torch.minimum(closest, self._sqdist(x, nxt)[:, 0])
        it = 0
        for it in range(1, self.max_iter + 1):
            label = self._sqdist(x, centers).argmin(1)
            sums = torch.zeros_like(centers).index_add_(0, label, x)
            counts = torch.bincount(label, minlength=self.n_textons).to(x.dtype)
            # An empty cluster keeps its centre (deterministic, and rare after k-means++).
            new = torch.where(counts[:, None] > 0, sums / counts.clamp_min(1)[:, None], centers)
            shift = float((new - centers).pow(2).sum(1).max())
            centers = new
            if shift <= self.tol:
                break
        self.n_iter_ = it
        self.centers_ = centers.to(torch.float32)
        self.inertia_ = float(self._sqdist(x, centers).min(1).values.sum())
        return self

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """Index of the nearest texton for each row of ``x (N, D)``."""
        if not hasattr(self, "centers_"):
            raise NotFittedError("TextonDictionary.predict: call fit first")
        return self._sqdist(x.to(torch.float32), self.centers_.to(x.device)).argmin(1)


def texton_histogram(responses: torch.Tensor, textons: torch.Tensor) -> torch.Tensor:
    """``(B, D, h, w)`` responses and ``(k, D)`` textons -> ``(B, k)`` histograms summing to 1."""
    b, d, h, w = responses.shape
    k = textons.shape[0]
    x = responses.flatten(2).transpose(1, 2)  # (B, hw, D)
    # argmin_k |x - t_k|^2 = argmin_k (|t_k|^2 - 2 x.t_k): |x|^2 is the same for all k.
    label = torch.baddbmm(textons.pow(2).sum(1).expand(b, 1, k), x, textons.T.expand(b, d, k), alpha=-2).argmin(-1)
    hist = responses.new_zeros((b, k)).scatter_add_(1, label, responses.new_ones(label.shape))
    return hist / float(h * w)


class Textons(Descriptor):
    """MR8 Textons as a module: ``(B, 1, h, w) -> (B, n_textons)``.

    ``fit(cells)`` draws ``pixels_per_cell`` random pixels (without
    replacement, seeded) from every training cell's MR8 responses and learns
    the texton dictionary with k-means; the dictionary is a persistent buffer
    (``textons``), so it travels in ``state_dict`` with the library.

    Args:
        n_textons: dictionary size and descriptor length (32).
        pixels_per_cell: pixels drawn per training cell (100).
        scales: MR8 edge/bar scales (1, 2, 4).
        n_orientations: MR8 orientations (6).
        seed: seeds pixel sampling and k-means.
        max_iter: k-means iterations at most.
        chunk_size: cells filtered at once during ``fit``.

    Example:
        >>> t = Textons(n_textons=4).fit(torch.rand(8, 1, 50, 50))
        >>> t(torch.rand(2, 1, 50, 50)).sum(1)
        tensor([1., 1.])
    """

    name = "textons"
    #: The fused CPU path's filtering (:meth:`MR8.fused_path`): ``"auto"``,
    #: or ``"parity"``, ``"mirror"``, ``"padded"`` to compare them.
    filtering = "auto"

    def __init__(
        self,
        n_textons: int = 32,
        pixels_per_cell: int = 100,
        scales=(1.0, 2.0, 4.0),
        n_orientations: int = 6,
        seed: int = 0,
        max_iter: int = 100,
        chunk_size: int = 2048,
    ):
        super().__init__()
        if not isinstance(n_textons, int) or n_textons < 1:
            raise ValueError(f"n_textons: expected a positive integer, got {n_textons!r}")
        if not isinstance(pixels_per_cell, int) or pixels_per_cell < 1:
            raise ValueError(f"textons_pixels_per_cell: expected a positive integer, got {pixels_per_cell!r}")
        self.n_textons, self.pixels_per_cell, self.seed = n_textons, pixels_per_cell, int(seed)
        self.max_iter, self.chunk_size = int(max_iter), int(chunk_size)
        self.mr8 = MR8(scales, n_orientations)
        self.scales = self.mr8.scales
        self.out_dim = n_textons
        n_resp = 2 + 2 * len(self.scales)
        # The dictionary is the one buffer (it moves with .to(device) and is
        # saved with a library); the bank's float64 kernels stay in self.mr8,
        # and the tensors computed from them (FFT spectra, conv weights) are
        # cached per device, dtype and cell size.
        self.register_buffer("textons", torch.zeros(n_textons, n_resp))
        self.register_buffer("fitted", torch.tensor(False))

    @property
    def min_size(self) -> int:
        return self.mr8.support

    @property
    def is_fitted(self) -> bool:
        return bool(self.fitted)

    @property
    def config(self):
        from asas_torch.config import DescriptorConfig

        return DescriptorConfig(
            name="textons", n_textons=self.n_textons, textons_pixels_per_cell=self.pixels_per_cell,
            textons_scales=list(self.scales), seed=self.seed, kmeans_iters=self.max_iter,
            chunk_size=self.chunk_size,
        )

    @classmethod
    def from_config(cls, cfg) -> "Textons":
        return cls(cfg.n_textons, cfg.textons_pixels_per_cell, cfg.textons_scales, 6, cfg.seed,
                   cfg.kmeans_iters, cfg.chunk_size)

    def sample_responses(self, cells: torch.Tensor) -> torch.Tensor:
        """The "giant matrix": ``pixels_per_cell`` MR8 vectors per cell, ``(N * p, 8)``."""
        cells = check_cells(cells, self.min_size, "Textons.fit")
        if cells.shape[0] == 0:
            raise ValueError("Textons.fit: no training cells given")
        hw = cells.shape[-2] * cells.shape[-1]
        p = min(self.pixels_per_cell, hw)
        gen = torch.Generator().manual_seed(self.seed)
        rows = []
        with torch.no_grad():
            for i in range(0, cells.shape[0], self.chunk_size):
                chunk = cells[i : i + self.chunk_size]
                resp = mr8_responses(chunk, self.mr8).flatten(2)  # (b, 8, hw)
                pick = torch.rand(chunk.shape[0], hw, generator=gen).argsort(1)[:, :p].to(resp.device)
                rows.append(torch.gather(resp, 2, pick[:, None].expand(-1, resp.shape[1], -1)).transpose(1, 2))
        return torch.cat(rows).reshape(-1, rows[0].shape[-1]).to(torch.float32)

    def fit(self, cells: torch.Tensor) -> "Textons":
        """Learn the texton dictionary from training cells ``(N, 1, h, w)``; returns ``self``."""
        giant = self.sample_responses(cells)
        kmeans = TextonDictionary(self.n_textons, self.max_iter, seed=self.seed).fit(giant)
        self.dictionary_ = kmeans
        self.textons.copy_(kmeans.centers_)
        self.fitted.fill_(True)
        return self

    def _check_fitted(self):
        if not self.is_fitted:
            raise NotFittedError(
                "Textons: the texton dictionary is not fitted; call fit(training_cells) or load a library "
                "state_dict that holds it"
            )

    def forward(self, cells: torch.Tensor) -> torch.Tensor:
        self._check_fitted()
        return super().forward(cells)

    def _describe(self, cells):
        if fused_cpu(cells):
            return self._describe_fused(cells)
        # Sub-batches: the responses (8 per pixel) and the pixel-to-texton
        # distances (k per pixel) of a whole 2,048-cell chunk would take ~0.8 GB.
        h, w = cells.shape[-2:]
        per_cell = (8 + self.n_textons) * h * w * cells.element_size() + self.mr8.bank(h, w).bytes_per_cell()
        parts = []
        for sl in memory_batches(cells.shape[0], per_cell, _TORCH_BUDGET):
            resp = mr8_responses(cells[sl], self.mr8)
            parts.append(texton_histogram(resp, self.textons.to(resp.device, resp.dtype)))
        return torch.cat(parts)

    def _describe_fused(self, cells):
        """CPU: the filtering in torch, then the MR8 maxima, the nearest
        texton and the histogram in one compiled pass over the filter outputs
        (:mod:`asas_torch.kernels`), with no ``(B, 38, h, w)`` responses
        or ``(B, 8, h, w)`` maxima in memory.

        The filtering (:meth:`MR8.fused_path`): for cells up to
        :data:`PARITY_MAX_SIDE` a side, the filters' parity parts on the cell
        by GEMMs (:mod:`.mirror_parity`; 38 real transforms of 50 x 50 per
        50 x 50 cell, measured 3x faster than the mirror FFT on one thread);
        then the FFT over the mirror period (:mod:`.mirror_fft`: 7 complex
        transforms of 98 x 98 for 50 x 50, against 19 of 100 x 100 padded)
        where it needs fewer FFT points than the padded FFT."""
        from asas_torch.kernels import mr8_mirror_histograms, mr8_parity_histograms, mr8_texton_histograms

        h, w = cells.shape[-2:]
        path, bank = self.mr8.fused_path(h, w, self.filtering)
        n_oriented = 2 * len(self.scales) * self.mr8.n_orientations
        dtype = torch.float64 if cells.dtype == torch.float64 else torch.float32
        hist = torch.empty((cells.shape[0], self.n_textons), dtype=dtype)  # one buffer (see mr8_texton_histograms)
        double = dtype == torch.float64
        per_cell = bank.bytes_per_cell(double)
        budget = (_PARITY_BUDGET if path == "parity" else _FUSED_BUDGET) * torch.get_num_threads()
        n_work = min(cells.shape[0], batch_size(per_cell, budget))
        if path == "parity":
            work = parity_work(bank, n_work, "cpu", double)
        else:
            work = fft_work(bank.fft if path == "mirror" else bank, n_work, "cpu", double)
        for sl in memory_batches(cells.shape[0], per_cell, budget):
            if path == "parity":
                comp = parity_components(cells[sl], bank, work)
                mr8_parity_histograms(comp, bank.parts, bank.signs, n_oriented, self.mr8.n_orientations,
                                      self.textons, out=hist[sl])
            elif path == "mirror":
                packed = correlate_mirror_packed(cells[sl], bank, work=work)
                mr8_mirror_histograms(packed, h, w, bank.transform, bank.weights, n_oriented,
                                      self.mr8.n_orientations, self.textons, out=hist[sl])
            else:
                packed, rows, cols = correlate_fft_packed(cells[sl], bank, work=work)
                mr8_texton_histograms(packed, rows, cols, n_oriented, self.mr8.n_orientations, self.textons,
                                      out=hist[sl])
        return hist.to(cells.dtype)

    def describe_image(self, images, cell_size):
        self._check_fitted()
        return super().describe_image(images, cell_size)

    def _repr_fields(self):
        return dict(n_textons=self.n_textons, pixels_per_cell=self.pixels_per_cell, scales=self.scales,
                    seed=self.seed, fitted=self.is_fitted)
