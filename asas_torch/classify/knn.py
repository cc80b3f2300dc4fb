"""Nearest-neighbour search and k-NN terrain classification (thesis 3.3).

The library is a ``(N, D)`` tensor; queries are streamed in chunks of
``chunk_size`` rows so memory stays ``O(chunk_size * N)`` whatever the number
of queries. Per chunk, squared Euclidean distances come from one matrix
product (``|l|^2 - 2 q.l``, with the library's squared norms as an extra row
and the queries' trailing 1; the query norm is constant per row and cannot
change the ranking, so it is added back only for the ``k`` winners).

The selection of the ``k`` smallest of ``N`` distances is the real cost (the
distance product with ``D = 32`` is cheap). A plain ``topk`` over ``N``
columns is replaced by an exact two-stage selection: the columns are split into
``G >= k`` strided groups, the minimum of each group is taken (a vectorised
elementwise ``min`` over contiguous rows), and the ``k`` groups with the
smallest minima are the only ones that can hold any of the ``k`` nearest
neighbours (an element smaller than the k-th smallest group minimum lies in a
group whose minimum is smaller still). ``topk`` then runs over those ``k``
groups only. On the CPU the second stage is one compiled pass per row
(:func:`~asas_torch.kernels.smallest_k_grouped`: the bound
by quickselect over the group minima, then only the groups under it), over
blocks of at most 512 queries so that a block's distances stay in cache.
With ``exact=True`` the winners' distances are recomputed
directly (``|q - l|^2`` on ``k`` rows) and re-sorted, so the returned order
does not suffer from the cancellation of the expanded form.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from asas_torch.kernels import fused_cpu

__all__ = ["knn_search", "vote", "KNNClassifier", "loo_neighbors"]

#: Query rows per distance block on the fused CPU path: 512 x 10,000
#: distances (20 MB) measured fastest on two cores, against 256 and 1,024.
_FUSED_ROWS = 512


def _as_tensor(x: Any, name: str, dtype=torch.float32) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach().to(dtype)
    try:
        return torch.as_tensor(np.asarray(x), dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot convert {type(x).__name__} to a tensor: {exc}") from None


def _check_2d(x: torch.Tensor, name: str, dim: int | None = None) -> None:
    if x.ndim != 2:
        raise ValueError(f"{name}: expected a (N, D) matrix, got shape {tuple(x.shape)}")
    if dim is not None and x.shape[1] != dim:
        raise ValueError(f"{name}: expected {dim} columns (the library's descriptor length), got {x.shape[1]}")


def _group_layout(n: int, k: int) -> tuple[int, int] | None:
    """(groups G, group size m) for the two-stage selection, or None when a
    plain topk is as cheap (small libraries)."""
    if n < 16 * k:
        return None
    # Work after the min pass is ~G (topk over groups) + k*m (topk over the
    # candidates); G*m >= n, so m ~ sqrt(n / k) balances the two.
    m = max(2, int(round(math.sqrt(n / k))))
    g = math.ceil(n / m)
    if g < k:
        return None
    return g, m


def knn_search(
    queries: torch.Tensor,
    library: torch.Tensor,
    k: int,
    chunk_size: int = 4096,
    library_sq_norms: torch.Tensor | None = None,
    exact: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` nearest library rows of every query row (Euclidean).

    Args:
        queries: ``(M, D)`` float tensor.
        library: ``(N, D)`` float tensor, ``N >= k``.
        k: neighbours per query.
        chunk_size: query rows per distance block (memory ~ chunk_size * N floats).
        library_sq_norms: optional precomputed ``(N,)`` squared row norms.
        exact: recompute the winners' distances directly and re-sort them
            (True); False keeps the expanded-form distances and order, which
            is all a vote needs.

    Returns:
        ``(distances, indices)``, both ``(M, k)``, sorted nearest first;
        distances are Euclidean (not squared).

    Example:
        >>> lib = torch.tensor([[0.0], [1.0], [3.0]])
        >>> d, i = knn_search(torch.tensor([[0.9]]), lib, k=2)
        >>> i.tolist()
        [[1, 0]]
    """
    queries = _as_tensor(queries, "queries")
    library = _as_tensor(library, "library")
    _check_2d(library, "library")
    _check_2d(queries, "queries", library.shape[1])
    n = library.shape[0]
    if not 1 <= k <= n:
        raise ValueError(f"k: must be between 1 and the library size {n}, got {k}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size: must be >= 1, got {chunk_size}")
    if queries.numel() and not torch.isfinite(queries).all():
        raise ValueError("queries: descriptors contain NaN or inf")
    m_rows = queries.shape[0]
    out_d = torch.empty(m_rows, k, dtype=torch.float32)
    out_i = torch.empty(m_rows, k, dtype=torch.int64)
    if m_rows == 0:
        return out_d, out_i
    sq = library_sq_norms if library_sq_norms is not None else (library * library).sum(1)
    layout = _group_layout(n, k)
    if layout is None:
        width = n
    else:
        g, m = layout
        width = g * m
        offsets = torch.arange(m, dtype=torch.int64) * g  # column j of group gi is gi + j*G
    # One product gives |l|^2 - 2 q.l: queries get a trailing 1, the library
    # (transposed, times -2) a trailing row of squared norms. Padded columns
    # (up to G*m) get +inf there and are never picked.
    dim = library.shape[1]
    lib_aug = torch.zeros(dim + 1, width, dtype=torch.float32)
    lib_aug[:dim, :n] = library.T * -2.0
    lib_aug[dim, :] = float("inf")
    lib_aug[dim, :n] = sq
    fused = layout is not None and fused_cpu(queries) and fused_cpu(library)
    if fused:  # imported here: Numba costs 0.3 s and 100 MB to load, so only when used
        from asas_torch.kernels import smallest_k_grouped
    rows = min(chunk_size, m_rows, _FUSED_ROWS) if fused else min(chunk_size, m_rows)
    buf = torch.empty(rows, width, dtype=torch.float32)
    q_aug = torch.ones(rows, dim + 1, dtype=torch.float32)
    with torch.no_grad():
        for start in range(0, m_rows, rows):
            q = queries[start : start + rows]
            b = q.shape[0]
            d = buf[:b]
            qa = q_aug[:b]
            qa[:, :dim] = q
            torch.mm(qa, lib_aug, out=d)
            if layout is None:
                part, idx = d.topk(k, dim=1, largest=False, sorted=True)
            elif fused:
                part, idx = smallest_k_grouped(d, d.view(b, m, g).amin(dim=1), k)
            else:
                # (b, m, G): the strided groups are the columns of each row block.
                group_min = d.view(b, m, g).amin(dim=1)
                _, gsel = group_min.topk(k, dim=1, largest=False, sorted=False)  # (b, k)
                cand = (gsel.unsqueeze(2) + offsets.view(1, 1, m)).view(b, k * m)
                part, pos = d.gather(1, cand).topk(k, dim=1, largest=False, sorted=True)
                idx = cand.gather(1, pos)
            if exact:
                # Exact distances of the winners, re-sorted: the expanded form
                # loses digits to cancellation when |q| and |l| are large.
                diff = library[idx] - q.unsqueeze(1)
                sqd = (diff * diff).sum(2)
                sqd, order = sqd.sort(dim=1, stable=True)
                idx = idx.gather(1, order)
            else:
                sqd = (part + (q * q).sum(1, keepdim=True)).clamp_min_(0.0)
            out_i[start : start + b] = idx
            out_d[start : start + b] = sqd.sqrt_()
    return out_d, out_i


def vote(neighbor_labels: torch.Tensor, n_classes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Majority vote over sorted neighbours; ties go to the class whose
    nearest member is nearer.

    Args:
        neighbor_labels: ``(M, k)`` int64 class indices, nearest first.
        n_classes: number of classes ``C``.

    Returns:
        ``(predictions (M,), vote shares (M, C))``; the shares sum to 1.

    Example:
        >>> vote(torch.tensor([[1, 0, 0, 1]]), 2)[0].tolist()  # 2-2 tie, class 1 is nearest
        [1]
    """
    m, k = neighbor_labels.shape
    onehot = torch.nn.functional.one_hot(neighbor_labels, n_classes)  # (M, k, C)
    counts = onehot.sum(1)
    # k - first position of the class among the neighbours (0 when absent).
    closeness = (onehot * torch.arange(k, 0, -1).view(1, k, 1)).amax(1)
    score = counts * (k + 1) + closeness
    return score.argmax(1), counts.to(torch.float32) / k


def _like_input(x: torch.Tensor, ref: Any) -> Any:
    return x if isinstance(ref, torch.Tensor) else x.numpy()


class KNNClassifier:
    """k-nearest-neighbour classifier (scikit-learn estimator style).

    Euclidean distance, majority vote, ties broken by the nearer neighbours,
    confidence = vote share. ``k = 1`` is the thesis's NN classifier.

    Args:
        k: neighbours (thesis: 25). Clipped to the library size at predict time.
        chunk_size: query rows per distance block (bounds memory).
        proba_weights: what :meth:`predict_proba` returns: ``"uniform"`` the
            vote shares (default), ``"distance"`` votes weighted by
            ``1 / (distance + eps)`` (``eps`` = 1e-3 of the query's k-th
            distance), the input of calibration
            (:mod:`asas_torch.classify.calibration`). ``predict`` is the
            majority vote either way.

    Example:
        >>> clf = KNNClassifier(k=1).fit(torch.tensor([[0.0], [1.0]]), torch.tensor([0, 1]))
        >>> clf.predict(torch.tensor([[0.8]])).tolist()
        [1]
    """

    def __init__(self, k: int = 25, chunk_size: int = 4096, proba_weights: str = "uniform"):
        self.k = k
        self.chunk_size = chunk_size
        self.proba_weights = proba_weights

    def fit(self, X: Any, y: Any, n_classes: int | None = None) -> "KNNClassifier":
        """Store the library.

        Args:
            X: ``(N, D)`` descriptors.
            y: ``(N,)`` integer class indices in ``[0, n_classes)``.
            n_classes: number of classes (default ``max(y) + 1``).
        """
        if not isinstance(self.k, int) or self.k < 1:
            raise ValueError(f"k: must be a positive integer, got {self.k!r}")
        X_t = _as_tensor(X, "X")
        _check_2d(X_t, "X")
        y_t = _as_tensor(y, "y", torch.int64).reshape(-1)
        if y_t.shape[0] != X_t.shape[0]:
            raise ValueError(f"y: {y_t.shape[0]} labels for {X_t.shape[0]} descriptors")
        if X_t.shape[0] == 0:
            raise ValueError("X: the library is empty")
        if not torch.isfinite(X_t).all():
            raise ValueError("X: descriptors contain NaN or inf")
        n_classes = int(y_t.max()) + 1 if n_classes is None else int(n_classes)
        if int(y_t.min()) < 0 or int(y_t.max()) >= n_classes:
            raise ValueError(f"y: labels must lie in [0, {n_classes}), got [{int(y_t.min())}, {int(y_t.max())}]")
        self.X_ = X_t.contiguous()
        self.y_ = y_t
        self.n_classes_ = n_classes
        self.classes_ = np.arange(n_classes)
        self.sq_norms_ = (self.X_ * self.X_).sum(1)
        return self

    def _k(self, k: int | None) -> int:
        if not hasattr(self, "X_"):
            raise RuntimeError("KNNClassifier: call fit() before predicting")
        return min(self.k if k is None else k, self.X_.shape[0])

    def kneighbors(self, X: Any, n_neighbors: int | None = None, return_distance: bool = True):
        """Distances ``(M, k)`` and indices ``(M, k)`` of the nearest library rows."""
        k = self._k(n_neighbors)
        d, i = knn_search(_as_tensor(X, "X"), self.X_, k, self.chunk_size, self.sq_norms_)
        if return_distance:
            return _like_input(d, X), _like_input(i, X)
        return _like_input(i, X)

    def _neighbor_labels(self, X: Any) -> torch.Tensor:
        k = self._k(None)
        _, idx = knn_search(_as_tensor(X, "X"), self.X_, k, self.chunk_size, self.sq_norms_, exact=False)
        return self.y_[idx]

    def predict_with_confidence(self, X: Any):
        """``(labels (M,), confidence (M,))``; confidence is the winner's vote share."""
        pred, share = vote(self._neighbor_labels(X), self.n_classes_)
        conf = share.gather(1, pred.unsqueeze(1)).squeeze(1)
        return _like_input(pred, X), _like_input(conf, X)

    def predict_proba(self, X: Any):
        """Vote shares ``(M, C)`` (``proba_weights="uniform"``) or
        distance-weighted vote shares (``"distance"``); rows sum to 1."""
        if self.proba_weights == "uniform":
            return _like_input(vote(self._neighbor_labels(X), self.n_classes_)[1], X)
        if self.proba_weights != "distance":
            raise ValueError(f"proba_weights: {self.proba_weights!r} is not one of uniform, distance")
        k = self._k(None)
        d, idx = knn_search(_as_tensor(X, "X"), self.X_, k, self.chunk_size, self.sq_norms_)
        eps = 1e-3 * d[:, -1:].clamp_min(1e-12)
        w = 1.0 / (d + eps)
        onehot = torch.nn.functional.one_hot(self.y_[idx], self.n_classes_).to(w.dtype)
        p = (onehot * w.unsqueeze(-1)).sum(1)
        return _like_input((p / p.sum(1, keepdim=True)).to(torch.float32), X)

    def predict(self, X: Any):
        """Class indices ``(M,)``."""
        return self.predict_with_confidence(X)[0]

    def score(self, X: Any, y: Any) -> float:
        """Mean accuracy (scikit-learn's convention)."""
        pred = _as_tensor(self.predict(_as_tensor(X, "X")), "pred", torch.int64)
        return float((pred == _as_tensor(y, "y", torch.int64).reshape(-1)).float().mean())


def loo_neighbors(
    library: torch.Tensor, k: int, groups: torch.Tensor | None = None, chunk_size: int = 1024
) -> torch.Tensor:
    """Leave-one-out neighbours of every library row: the ``k`` nearest other
    rows, skipping rows of the same group (a scene) when ``groups`` is given
    (``-1`` = no group: only the row itself is skipped).

    Used to learn adaptive IT thresholds from the library's own predictions
    without letting a cell (or its panorama) vote for itself.

    Returns:
        ``(N, k')`` int64 indices, nearest first, ``k' = min(k, N - 1)``.
        A row with fewer than ``k'`` eligible rows (a library of one scene)
        gets ineligible ones at the end (their distance is +inf).

    Example:
        >>> loo_neighbors(torch.tensor([[0.0], [0.1], [5.0]]), 1)[:, 0].tolist()
        [1, 0, 1]
    """
    lib = _as_tensor(library, "library")
    _check_2d(lib, "library")
    n = lib.shape[0]
    kk = min(k, n - 1)
    if kk < 1:
        return torch.zeros(n, 0, dtype=torch.int64)
    sq = (lib * lib).sum(1)
    g = None if groups is None else torch.as_tensor(groups, dtype=torch.int64).reshape(-1)
    out = torch.empty(n, kk, dtype=torch.int64)
    with torch.no_grad():
        for s in range(0, n, chunk_size):
            q = lib[s : s + chunk_size]
            b = q.shape[0]
            d = torch.addmm(sq.unsqueeze(0), q, lib.T, alpha=-2.0)
            rows = torch.arange(b)
            d[rows, rows + s] = float("inf")
            if g is not None:
                gq = g[s : s + b]
                same = (gq.unsqueeze(1) == g.unsqueeze(0)) & (gq.unsqueeze(1) >= 0)
                d.masked_fill_(same, float("inf"))
            _, idx = d.topk(kk, dim=1, largest=False, sorted=True)
            out[s : s + b] = idx
    return out
