"""Nearest-neighbour search and k-NN terrain classification (thesis 3.3).

The library is a ``(N, D)`` tensor; queries are streamed in blocks so memory
stays bounded whatever the number of queries. Squared Euclidean distances
come from one matrix product (``|l|^2 - 2 q.l``: the library, transposed and
times -2, gets its squared norms as an extra row and the queries a trailing
1; the query norm is constant per row and cannot change the ranking, so it
is added back only for the ``k`` winners).

On the CPU (:func:`~asas_torch.kernels.smallest_k_update`) the library is cut
into tiles of at most 5,120 rows, stored once in the product's layout
(:class:`PreparedLibrary`). A block of 64 queries (256 once every thread
gets four such blocks) times one tile is a distance tile of 1.3 MB (5.2 MB)
that stays in the core's cache (L2, or L3 for the large blocks, which read
each library tile a quarter as often); the compiled kernel
merges it into each query's running ``k`` smallest before the next tile is
computed, so no ``(queries, N)`` block goes through memory (at 100,000
library rows that block was the whole cost). Per query and tile: the minima
of ``G = 256`` strided column groups, then only the groups whose minimum is
under the running ``k``-th smallest (on the first tile: a bound with at
least ``k`` group minima under it) are examined. The selection is exact;
among equal distances the lower library row comes first. Large searches
(2,048 queries or more on 2 threads) of float32 libraries of 20,000 rows or
more, on CPUs with int8 dot products, take an int8 product instead: lower bounds of the distances select ``2k`` candidates,
whose direct distances give the ``k`` nearest, and a certificate proves
that no other row is nearer (a query without one is searched again in
float32): :mod:`.knn_tiles`.

Elsewhere (CUDA, or inputs tracked by autograd) the same product is followed
by ``topk`` over the block: the torch definition, any device.

With ``exact=True`` the winners' distances are recomputed directly
(``|q - l|^2`` on ``k`` rows) and re-sorted, so the returned order does not
suffer from the cancellation of the expanded form. float64 inputs are
searched in float64, float32 in float32; everything stays on the library's
device.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from sklearn.base import BaseEstimator, ClassifierMixin

from asas_torch.kernels import fused_cpu

from .knn_tiles import PreparedLibrary, tiled_search

__all__ = ["knn_search", "vote", "check_class_weight", "class_vote_weights", "KNNClassifier", "loo_neighbors", "PreparedLibrary"]

#: Libraries under this many rows per neighbour take one plain ``topk``.
_MIN_ROWS_PER_K = 16


def _as_tensor(x: Any, name: str, dtype=torch.float32) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach().to(dtype)
    try:
        return torch.as_tensor(np.asarray(x), dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot convert {type(x).__name__} to a tensor: {exc}") from None


def _as_float(x: Any, name: str) -> torch.Tensor:
    """A float tensor: float64 stays float64, anything else becomes float32."""
    is64 = (x.dtype == torch.float64) if isinstance(x, torch.Tensor) else (np.asarray(x).dtype == np.float64)
    return _as_tensor(x, name, torch.float64 if is64 else torch.float32)


def _check_2d(x: torch.Tensor, name: str, dim: int | None = None) -> None:
    if x.ndim != 2:
        raise ValueError(f"{name}: expected a (N, D) matrix, got shape {tuple(x.shape)}")
    if dim is not None and x.shape[1] != dim:
        raise ValueError(f"{name}: expected {dim} columns (the library's descriptor length), got {x.shape[1]}")


def knn_search(
    queries: torch.Tensor,
    library: torch.Tensor | PreparedLibrary,
    k: int,
    chunk_size: int = 4096,
    library_sq_norms: torch.Tensor | None = None,
    exact: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` nearest library rows of every query row (Euclidean).

    Args:
        queries: ``(M, D)`` float tensor (moved to the library's device).
        library: ``(N, D)`` float tensor, ``N >= k``, or a
            :class:`PreparedLibrary` of one.
        k: neighbours per query.
        chunk_size: query rows per distance block on the torch path (memory
            ~ chunk_size * N values; the CPU path uses blocks of at most 64).
        library_sq_norms: optional precomputed ``(N,)`` squared row norms.
        exact: recompute the winners' distances directly and re-sort them
            (True); False keeps the expanded-form distances and order, which
            is all a vote needs (on the int8 path: the direct distance, less
            and then plus ``|q|^2``).

    Returns:
        ``(distances, indices)``, both ``(M, k)`` on the library's device,
        sorted nearest first; distances are Euclidean (not squared), float64
        when the library or the queries are, else float32.

    Example:
        >>> lib = torch.tensor([[0.0], [1.0], [3.0]])
        >>> d, i = knn_search(torch.tensor([[0.9]]), lib, k=2)
        >>> i.tolist()
        [[1, 0]]
    """
    if not isinstance(library, PreparedLibrary):
        lib_t = _as_float(library, "library")
        _check_2d(lib_t, "library")
        q_t = _as_float(queries, "queries")
        if q_t.dtype == torch.float64:
            lib_t = lib_t.to(torch.float64)
        library = PreparedLibrary(lib_t, library_sq_norms)
    lib = library.library
    queries = _as_tensor(queries, "queries", lib.dtype).to(lib.device)
    _check_2d(queries, "queries", lib.shape[1])
    n = lib.shape[0]
    if not 1 <= k <= n:
        raise ValueError(f"k: must be between 1 and the library size {n}, got {k}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size: must be >= 1, got {chunk_size}")
    if queries.numel() and not torch.isfinite(queries).all():
        raise ValueError("queries: descriptors contain NaN or inf")
    m_rows = queries.shape[0]
    out_d = torch.empty(m_rows, k, dtype=lib.dtype, device=lib.device)
    out_i = torch.empty(m_rows, k, dtype=torch.int64, device=lib.device)
    if m_rows == 0:
        return out_d, out_i
    fused = n >= _MIN_ROWS_PER_K * k and k <= library.n_groups and fused_cpu(queries) and fused_cpu(lib)
    rows = min(chunk_size, m_rows)
    dim = lib.shape[1]
    with torch.no_grad():
        if fused:
            # The running k smallest (expanded form) straight into the output.
            tiled_search(queries, library, out_d, out_i)
        else:
            flat = library.flat
            q_aug = torch.ones(rows, dim + 1, dtype=lib.dtype, device=lib.device)
            buf = torch.empty(rows, flat.shape[1], dtype=lib.dtype, device=lib.device)
        for start in range(0, m_rows, rows):
            q = queries[start : start + rows]
            b = q.shape[0]
            if fused:
                part, idx = out_d[start : start + b], out_i[start : start + b]
            else:
                q_aug[:b, :dim] = q
                torch.mm(q_aug[:b], flat, out=buf[:b])
                part, idx = buf[:b].topk(k, dim=1, largest=False, sorted=True)
            if exact:
                # Exact distances of the winners, re-sorted: the expanded form
                # loses digits to cancellation when |q| and |l| are large.
                diff = lib[idx] - q.unsqueeze(1)
                sqd = (diff * diff).sum(2)
                sqd, order = sqd.sort(dim=1, stable=True)
                idx = idx.gather(1, order)
            else:
                sqd = (part + (q * q).sum(1, keepdim=True)).clamp_min_(0.0)
            out_i[start : start + b] = idx
            out_d[start : start + b] = sqd.sqrt_()
    return out_d, out_i


def check_class_weight(class_weight: str | None) -> str | None:
    """``class_weight`` as the vote weighting it names: None (also for the
    config's ``"none"``) or ``"balanced"``; anything else is a ``ValueError``
    naming it."""
    if class_weight is None or class_weight == "none":
        return None
    if class_weight != "balanced":
        raise ValueError(f"class_weight: {class_weight!r} is not one of 'balanced', 'none', None")
    return class_weight


def class_vote_weights(labels: torch.Tensor, n_classes: int, class_weight: str | None) -> torch.Tensor | None:
    """Per-class vote weights ``(C,)`` float64 for a library's ``labels``:
    None for ``class_weight`` None or ``"none"`` (the config's spelling;
    plain majority); for ``"balanced"``
    scikit-learn's ``n / (C' * n_c)`` (``C'`` the classes present, 0 for an
    absent class), so a vote share divided by the class's library share:
    the decision that maximises the per-class average accuracy (equal
    priors) rather than the overall accuracy.

    Example:
        >>> class_vote_weights(torch.tensor([0, 0, 0, 1]), 2, "balanced").tolist()
        [0.6666666666666666, 2.0]
    """
    if check_class_weight(class_weight) is None:
        return None
    counts = torch.bincount(labels.reshape(-1).cpu(), minlength=n_classes).to(torch.float64)
    present = counts > 0
    w = torch.zeros(n_classes, dtype=torch.float64)
    w[present] = counts.sum() / (int(present.sum()) * counts[present])
    return w.to(labels.device)


def vote(neighbor_labels: torch.Tensor, n_classes: int,
         class_weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Majority vote over sorted neighbours; ties go to the class whose
    nearest member is nearer.

    Args:
        neighbor_labels: ``(M, k)`` int64 class indices, nearest first.
        n_classes: number of classes ``C``.
        class_weights: ``(C,)`` weight of one vote per class
            (:func:`class_vote_weights`); None counts every vote as 1.

    Returns:
        ``(predictions (M,), vote shares (M, C))``; the shares (of the
        weighted votes) sum to 1.

    Example:
        >>> vote(torch.tensor([[1, 0, 0, 1]]), 2)[0].tolist()  # 2-2 tie, class 1 is nearest
        [1]
        >>> vote(torch.tensor([[0, 0, 1]]), 2, torch.tensor([0.6, 3.0]))[0].tolist()  # 1.2 against 3.0
        [1]
    """
    m, k = neighbor_labels.shape
    counts = torch.zeros(m, n_classes, dtype=torch.int64, device=neighbor_labels.device)
    counts.scatter_add_(1, neighbor_labels, torch.ones_like(neighbor_labels))
    # k - first position of the class among the neighbours (0 when absent).
    rank = torch.arange(k, 0, -1, device=neighbor_labels.device).expand(m, k)
    closeness = torch.zeros_like(counts).scatter_reduce_(1, neighbor_labels, rank, reduce="amax")
    if class_weights is None:
        score = counts * (k + 1) + closeness
        return score.argmax(1), counts.to(torch.float32) / k
    weighted = counts.to(torch.float64) * torch.as_tensor(class_weights, dtype=torch.float64,
                                                          device=counts.device)
    # Equal weighted counts (to rounding) are a tie: the nearer class wins.
    top = weighted.max(1, keepdim=True).values
    tied = (weighted > 0) & (weighted >= top * (1.0 - 1e-9))
    pred = torch.where(tied, closeness, -1).argmax(1)
    return pred, (weighted / weighted.sum(1, keepdim=True)).to(torch.float32)


def _like_input(x: torch.Tensor, ref: Any) -> Any:
    return x if isinstance(ref, torch.Tensor) else x.cpu().numpy()


class KNNClassifier(ClassifierMixin, BaseEstimator):
    """k-nearest-neighbour classifier (a scikit-learn estimator).

    Euclidean distance, majority vote (or votes weighted per class,
    ``class_weight``), ties broken by the nearer neighbours, confidence =
    vote share. ``k = 1`` is the thesis's NN classifier.
    ``__init__`` stores its arguments unchanged (``clone``, ``get_params``,
    ``GridSearchCV`` and ``cross_val_score`` work on it); they are checked
    in :meth:`fit`.

    Args:
        k: neighbours (thesis: 25). Clipped to the library size at predict time.
        chunk_size: query rows per distance block (bounds memory).
        proba_weights: what :meth:`predict_proba` returns: ``"uniform"`` the
            vote shares (default), ``"distance"`` votes weighted by
            ``1 / (distance + eps)`` (``eps`` = 1e-3 of the query's k-th
            distance), the input of calibration
            (:mod:`asas_torch.classify.calibration`). ``predict`` is the
            vote (majority, or class-weighted) either way.
        class_weight: None or ``"none"`` (every vote counts 1, the thesis's
            vote) or
            ``"balanced"``: each vote weighted by ``n / (C * n_c)`` of its
            class in the library (:func:`class_vote_weights`), in
            :meth:`predict` and :meth:`predict_proba` alike; for libraries
            whose classes are unequally represented.

    Attributes (learned in :meth:`fit`):
        X_: ``(N, D)`` the library (float64 if given so, else float32), on
            the device ``X`` was on; ``y_``: ``(N,)`` int64 labels there.
        n_classes_, classes_: the number of classes and ``arange(n_classes_)``.
        class_weights_: ``(C,)`` float64 vote weights, or None.
        sq_norms_: ``(N,)`` squared row norms; ``prepared_``: the library in
            the layout of the distance product (:class:`PreparedLibrary`).

    Predictions come back as tensors on the library's device for tensor
    input, as numpy arrays for anything else.

    Example:
        >>> clf = KNNClassifier(k=1).fit(torch.tensor([[0.0], [1.0]]), torch.tensor([0, 1]))
        >>> clf.predict(torch.tensor([[0.8]])).tolist()
        [1]
    """

    def __init__(self, k: int = 25, chunk_size: int = 4096, proba_weights: str = "uniform",
                 class_weight: str | None = None):
        self.k = k
        self.chunk_size = chunk_size
        self.proba_weights = proba_weights
        self.class_weight = class_weight

    def fit(self, X: Any, y: Any, n_classes: int | None = None) -> "KNNClassifier":
        """Store the library.

        Args:
            X: ``(N, D)`` descriptors.
            y: ``(N,)`` integer class indices in ``[0, n_classes)``.
            n_classes: number of classes (default ``max(y) + 1``).
        """
        for name in ("k", "chunk_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name}: must be a positive integer, got {v!r}")
        if self.proba_weights not in ("uniform", "distance"):
            raise ValueError(f"proba_weights: {self.proba_weights!r} is not one of uniform, distance")
        X_t = _as_float(X, "X")
        _check_2d(X_t, "X")
        y_t = _as_tensor(y, "y", torch.int64).reshape(-1).to(X_t.device)
        if y_t.shape[0] != X_t.shape[0]:
            raise ValueError(f"y: {y_t.shape[0]} labels for {X_t.shape[0]} descriptors")
        if X_t.shape[0] == 0:
            raise ValueError("X: the library is empty")
        if not torch.isfinite(X_t).all():
            raise ValueError("X: descriptors contain NaN or inf")
        n_classes = int(y_t.max()) + 1 if n_classes is None else int(n_classes)
        if int(y_t.min()) < 0 or int(y_t.max()) >= n_classes:
            raise ValueError(f"y: labels must lie in [0, {n_classes}), got [{int(y_t.min())}, {int(y_t.max())}]")
        # Copies: whoever passed X may change it in place afterwards.
        self.X_ = X_t.clone(memory_format=torch.contiguous_format)
        self.y_ = y_t.clone()
        self.n_classes_ = n_classes
        self.classes_ = np.arange(n_classes)
        self.class_weights_ = class_vote_weights(self.y_, n_classes, self.class_weight)
        self.sq_norms_ = (self.X_ * self.X_).sum(1)
        self.prepared_ = PreparedLibrary(self.X_, self.sq_norms_)
        return self

    def _k(self, k: int | None) -> int:
        if not hasattr(self, "X_"):
            raise RuntimeError("KNNClassifier: call fit() before predicting")
        return min(self.k if k is None else k, self.X_.shape[0])

    def _search(self, X: Any, k: int, exact: bool) -> tuple[torch.Tensor, torch.Tensor]:
        return knn_search(_as_tensor(X, "X", self.X_.dtype), self.prepared_, k, self.chunk_size, exact=exact)

    def kneighbors(self, X: Any, n_neighbors: int | None = None, return_distance: bool = True):
        """Distances ``(M, k)`` and indices ``(M, k)`` of the nearest library rows."""
        d, i = self._search(X, self._k(n_neighbors), exact=True)
        if return_distance:
            return _like_input(d, X), _like_input(i, X)
        return _like_input(i, X)

    def _neighbor_labels(self, X: Any) -> torch.Tensor:
        return self.y_[self._search(X, self._k(None), exact=False)[1]]

    def predict_with_confidence(self, X: Any):
        """``(labels (M,), confidence (M,))``; confidence is the winner's vote share."""
        pred, share = vote(self._neighbor_labels(X), self.n_classes_, self.class_weights_)
        conf = share.gather(1, pred.unsqueeze(1)).squeeze(1)
        return _like_input(pred, X), _like_input(conf, X)

    def predict_proba(self, X: Any):
        """Vote shares ``(M, C)`` (``proba_weights="uniform"``) or
        distance-weighted vote shares (``"distance"``); rows sum to 1."""
        if self.proba_weights == "uniform":
            return _like_input(vote(self._neighbor_labels(X), self.n_classes_, self.class_weights_)[1], X)
        if self.proba_weights != "distance":
            raise ValueError(f"proba_weights: {self.proba_weights!r} is not one of uniform, distance")
        d, idx = self._search(X, self._k(None), exact=True)
        eps = 1e-3 * d[:, -1:].clamp_min(1e-12)
        w = 1.0 / (d + eps)
        if self.class_weights_ is not None:
            w = w * self.class_weights_.to(w.dtype)[self.y_[idx]]
        onehot = torch.nn.functional.one_hot(self.y_[idx], self.n_classes_).to(w.dtype)
        p = (onehot * w.unsqueeze(-1)).sum(1)
        return _like_input((p / p.sum(1, keepdim=True)).to(torch.float32), X)

    def predict(self, X: Any):
        """Class indices ``(M,)``."""
        return self.predict_with_confidence(X)[0]

    def score(self, X: Any, y: Any, sample_weight: Any = None) -> float:
        """Mean accuracy (scikit-learn's convention), optionally weighted."""
        pred = _as_tensor(self.predict(_as_tensor(X, "X", self.X_.dtype)), "pred", torch.int64).cpu()
        hit = (pred == _as_tensor(y, "y", torch.int64).reshape(-1)).double()
        if sample_weight is None:
            return float(hit.mean())
        w = _as_tensor(sample_weight, "sample_weight", torch.float64).reshape(-1)
        return float((hit * w).sum() / w.sum())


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
    lib = _as_float(library, "library")
    _check_2d(lib, "library")
    n = lib.shape[0]
    kk = min(k, n - 1)
    if kk < 1:
        return torch.zeros(n, 0, dtype=torch.int64, device=lib.device)
    sq = (lib * lib).sum(1)
    g = None if groups is None else torch.as_tensor(groups, dtype=torch.int64).reshape(-1).to(lib.device)
    out = torch.empty(n, kk, dtype=torch.int64, device=lib.device)
    with torch.no_grad():
        for s in range(0, n, chunk_size):
            q = lib[s : s + chunk_size]
            b = q.shape[0]
            d = torch.addmm(sq.unsqueeze(0), q, lib.T, alpha=-2.0)
            rows = torch.arange(b, device=lib.device)
            d[rows, rows + s] = float("inf")
            if g is not None:
                gq = g[s : s + b]
                same = (gq.unsqueeze(1) == g.unsqueeze(0)) & (gq.unsqueeze(1) >= 0)
                d.masked_fill_(same, float("inf"))
            _, idx = d.topk(kk, dim=1, largest=False, sorted=True)
            out[s : s + b] = idx
    return out
