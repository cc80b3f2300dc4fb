"""k-NN search and voting, IT, grouped k selection, SVM, metrics."""

import numpy as np
import pytest
import torch

from asas_torch.classify.knn import KNNClassifier, knn_search, loo_neighbors, vote
from asas_torch.classify.metrics import confusion_matrix, per_class_accuracy, summarize
from asas_torch.classify.selection import grouped_folds, select_k
from asas_torch.classify.svm import SVMClassifier
from asas_torch.classify.thresholding import (
    IntensityThresholder,
    apply_rules,
    learn_threshold,
    learn_threshold_from_predictions,
)


class TestKNNSearch:
    def test_hand_made_neighbours(self):
        lib = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [5.0, 5.0]])
        d, i = knn_search(torch.tensor([[0.9, 0.1]]), lib, k=3)
        assert i.tolist() == [[1, 0, 2]]
        expected = [np.hypot(0.1, 0.1), np.hypot(0.9, 0.1), np.hypot(0.9, 1.9)]
        np.testing.assert_allclose(d[0].numpy(), expected, rtol=1e-5)

    @pytest.mark.parametrize("n,chunk", [(40, 7), (2000, 333)])  # plain topk path and two-stage path
    def test_matches_sklearn_neighbours(self, n, chunk):
        from sklearn.neighbors import NearestNeighbors

        rng = np.random.default_rng(n)
        lib = rng.standard_normal((n, 32)).astype(np.float32)
        q = rng.standard_normal((500, 32)).astype(np.float32)
        k = min(25, n)
        d, i = knn_search(torch.from_numpy(q), torch.from_numpy(lib), k, chunk_size=chunk)
        sd, si = NearestNeighbors(n_neighbors=k, algorithm="brute").fit(lib).kneighbors(q)
        assert (i.numpy() == si).mean() > 0.999
        np.testing.assert_allclose(d.numpy(), sd, atol=1e-4)

    def test_chunk_size_does_not_change_result(self):
        g = torch.Generator().manual_seed(0)
        lib, q = torch.randn(1500, 8, generator=g), torch.randn(300, 8, generator=g)
        a = knn_search(q, lib, 25, chunk_size=1)[1]
        b = knn_search(q, lib, 25, chunk_size=10_000)[1]
        assert torch.equal(a, b)

    def test_errors(self):
        with pytest.raises(ValueError, match="k: must be between 1 and the library size 3"):
            knn_search(torch.zeros(1, 2), torch.zeros(3, 2), k=4)
        with pytest.raises(ValueError, match="expected 2 columns"):
            knn_search(torch.zeros(1, 3), torch.zeros(3, 2), k=1)


    def test_nonfinite_queries_are_refused(self):
        with pytest.raises(ValueError, match="queries: descriptors contain NaN or inf"):
            knn_search(torch.tensor([[0.0, float("nan")]]), torch.zeros(3, 2), k=1)

    def test_fused_selection_equals_torch_topk(self, monkeypatch):
        """The compiled tiled selection (CPU) returns what the torch
        definition (product + topk) returns, on data with many exact ties."""
        import asas_torch.classify.knn as knn_module

        g = torch.Generator().manual_seed(5)
        lib = torch.randint(0, 4, (3001, 6), generator=g).float()  # ties everywhere
        q = torch.randint(0, 4, (700, 6), generator=g).float()
        fused = knn_search(q, lib, 25, exact=False)
        monkeypatch.setattr(knn_module, "fused_cpu", lambda t: False)
        plain = knn_search(q, lib, 25, exact=False)
        assert torch.allclose(fused[0], plain[0])
        # Equal distances in either order are both right; the sorted
        # distances agree, and every returned index is at its distance.
        sq = ((lib[fused[1]] - q[:, None]) ** 2).sum(2).sqrt()
        assert torch.allclose(sq, fused[0], atol=1e-5)
        # The fused path breaks ties by the lower library row: a stable
        # sort of the exact distances gives the same indices.
        ref = ((q[:, None].double() - lib[None].double()) ** 2).sum(2).sort(dim=1, stable=True)[1][:, :25]
        assert torch.equal(fused[1], ref)


def _brute64(q, lib, k):
    """Independent reference: every distance in float64, stable sort."""
    d = ((q.double()[:, None] - lib.double()[None]) ** 2).sum(2)
    s, i = d.sort(dim=1, stable=True)
    return s[:, :k].sqrt(), i[:, :k]


class TestTiledSearch:
    """The CPU path over several library tiles against a float64 brute force."""

    def test_many_tiles_equal_float64_brute_force(self):
        g = torch.Generator().manual_seed(3)
        lib = torch.randn(25_000, 32, generator=g)  # three tiles of 8,448 rows
        q = torch.randn(150, 32, generator=g)
        d, i = knn_search(q, lib, 25)
        rd, ri = _brute64(q, lib, 25)
        # Same neighbours up to float32 near-ties: where indices differ the
        # float64 distances agree to float32 rounding.
        assert (i == ri).float().mean() > 0.999
        np.testing.assert_allclose(d.numpy(), rd.numpy(), rtol=1e-5, atol=1e-5)

    def test_library_in_worst_order(self):
        """A library sorted from far to near (every new row would enter the
        running k smallest) and one with the nearest rows last."""
        g = torch.Generator().manual_seed(4)
        lib = torch.randn(12_000, 8, generator=g)
        q = torch.zeros(1, 8)
        far_first = lib[(lib * lib).sum(1).argsort(descending=True)]
        for library in (far_first, far_first.flip(0)):
            d, i = knn_search(q, library, 25, exact=False)
            assert torch.equal(i, _brute64(q, library, 25)[1])

    def test_more_neighbours_than_groups_take_the_torch_path(self):
        g = torch.Generator().manual_seed(8)
        lib = torch.randn(5000, 6, generator=g)  # one tile of 256 groups; k = 300 > 256
        q = torch.randn(40, 6, generator=g)
        d, i = knn_search(q, lib, 300)
        rd, ri = _brute64(q, lib, 300)
        assert (i == ri).float().mean() > 0.999
        np.testing.assert_allclose(d.numpy(), rd.numpy(), rtol=1e-5, atol=1e-5)

    def test_tile_size_does_not_change_the_result(self, monkeypatch):
        import asas_torch.classify.knn as knn_module
        import asas_torch.classify.knn_tiles as knn_tiles

        g = torch.Generator().manual_seed(6)
        lib = torch.randint(0, 3, (6000, 5), generator=g).float()  # ties: the lower row must win
        q = torch.randint(0, 3, (200, 5), generator=g).float()
        one = knn_search(q, lib, 25, exact=False)
        monkeypatch.setattr(knn_tiles, "_TILE_ROWS", 1000)
        monkeypatch.setattr(knn_tiles, "_TILE_GROUPS", 40)
        six = knn_search(q, lib, 25, exact=False)
        assert knn_module.PreparedLibrary(lib).tiles.shape[0] == 6
        assert torch.equal(one[1], six[1]) and torch.equal(one[0], six[0])
        assert torch.equal(one[1], _brute64(q, lib, 25)[1])

    def test_large_blocks_give_the_small_blocks_result(self):
        """A search of many queries takes 256-row blocks; the same queries
        in searches too small for them (64-row blocks) give the same
        neighbours and distances, ties to the lower row included."""
        import asas_torch.classify.knn_tiles as knn_tiles

        g = torch.Generator().manual_seed(12)
        lib = torch.randint(0, 4, (7000, 6), generator=g).float()  # two tiles, many ties
        q = torch.randint(0, 4, (2 * knn_tiles._LARGE_BLOCK_ROWS * knn_tiles._LARGE_BLOCKS_PER_THREAD + 37, 6),
                          generator=g).float()
        import asas_torch.kernels as kernels

        seen, update = [], kernels.smallest_k_update  # the block sizes the merge gets

        def spy(tile, *args):
            seen.append(tile.shape[0])
            return update(tile, *args)

        threads = torch.get_num_threads()
        try:
            torch.set_num_threads(2)
            with pytest.MonkeyPatch.context() as mp:
                mp.setattr(kernels, "smallest_k_update", spy)
                big = knn_search(q, lib, 25, exact=False)
        finally:
            torch.set_num_threads(threads)
        assert max(seen) == knn_tiles._LARGE_BLOCK_ROWS
        parts = [knn_search(q[s:s + 300], lib, 25, exact=False) for s in range(0, len(q), 300)]
        assert torch.equal(big[1], torch.cat([p[1] for p in parts]))
        assert torch.equal(big[0], torch.cat([p[0] for p in parts]))
        assert torch.equal(big[1][:50], _brute64(q[:50], lib, 25)[1])

    def test_concurrent_searches_restore_the_thread_count(self):
        """Searches lend torch's threads to their own workers; searches from
        several threads at once give the same results and leave the count
        as it was."""
        import threading

        g = torch.Generator().manual_seed(9)
        lib, q = torch.randn(6000, 8, generator=g), torch.randn(700, 8, generator=g)
        ref = knn_search(q, lib, 10, exact=False)[1]
        before = torch.get_num_threads()
        out = [None] * 4

        def run(j):
            out[j] = knn_search(q, lib, 10, exact=False)[1]

        threads = [threading.Thread(target=run, args=(j,)) for j in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert torch.get_num_threads() == before
        assert all(torch.equal(o, ref) for o in out)

    def test_float64_is_searched_in_float64(self):
        """Rows 1e-3 apart far from the origin: float32's expanded form
        cannot tell them apart, float64 can."""
        g = torch.Generator().manual_seed(7)
        lib = 100 + 1e-3 * torch.randn(2000, 4, generator=g, dtype=torch.float64)
        q = 100 + 1e-3 * torch.randn(50, 4, generator=g, dtype=torch.float64)
        d, i = knn_search(q, lib, 5)
        rd, ri = _brute64(q, lib, 5)
        assert d.dtype == torch.float64 and torch.equal(i, ri)
        np.testing.assert_allclose(d.numpy(), rd.numpy(), rtol=1e-6)
        _, i32 = knn_search(q.float(), lib.float(), 5)
        assert not torch.equal(i32, ri)  # the reason float64 is kept
        clf = KNNClassifier(5).fit(lib.numpy(), np.arange(2000) % 3)
        assert clf.X_.dtype == torch.float64
        assert np.array_equal(clf.kneighbors(q.numpy(), return_distance=False), ri.numpy())


class TestSmallestKUpdate:
    """The compiled running k smallest against a stable sort."""

    @staticmethod
    def _run(d, n_groups, k, tile_width):
        from asas_torch.kernels import smallest_k_update

        vals = torch.full((d.shape[0], k), float("inf"), dtype=d.dtype)
        idx = torch.full((d.shape[0], k), -1, dtype=torch.int64)
        for c0 in range(0, d.shape[1], tile_width):
            smallest_k_update(d[:, c0 : c0 + tile_width].contiguous(), c0, n_groups, vals, idx)
        return vals, idx

    @pytest.mark.parametrize("n_groups,tile,k,dtype", [(50, 400, 25, torch.float32), (25, 100, 25, torch.float32),
                                                       (40, 40, 3, torch.float64), (7, 210, 1, torch.float32),
                                                       # odd numbers of runs per group (9 and 3): the
                                                       # group minima alternate between two buffers
                                                       (30, 270, 10, torch.float32), (16, 48, 5, torch.float64)])
    def test_equals_stable_sort(self, n_groups, tile, k, dtype):
        g = torch.Generator().manual_seed(n_groups * tile + k)
        d = torch.randn(90, 3 * tile, generator=g, dtype=dtype)
        d[:, -3:] = float("inf")  # padding columns
        vals, idx = self._run(d, n_groups, k, tile)
        ref_v, ref_i = d.sort(dim=1, stable=True)
        assert torch.equal(vals, ref_v[:, :k]) and torch.equal(idx, ref_i[:, :k])

    def test_ties_go_to_the_lower_column(self):
        g = torch.Generator().manual_seed(1)
        d = torch.randint(0, 5, (60, 400), generator=g).float()
        vals, idx = self._run(d, 20, 12, 200)
        ref_v, ref_i = d.sort(dim=1, stable=True)
        assert torch.equal(vals, ref_v[:, :12]) and torch.equal(idx, ref_i[:, :12])

    def test_serial_equals_parallel(self):
        d = torch.rand(100, 1200, generator=torch.Generator().manual_seed(2))
        threads = torch.get_num_threads()
        try:
            torch.set_num_threads(1)
            one = self._run(d, 30, 25, 600)
            torch.set_num_threads(2)
            two = self._run(d, 30, 25, 600)
        finally:
            torch.set_num_threads(threads)
        assert torch.equal(one[0], two[0]) and torch.equal(one[1], two[1])

    def test_bad_shapes_are_refused(self):
        from asas_torch.kernels import smallest_k_update

        v, i = torch.zeros(4, 2), torch.zeros(4, 2, dtype=torch.int64)
        with pytest.raises(ValueError, match="do not fit"):
            smallest_k_update(torch.rand(4, 10), 0, 3, v, i)  # 10 columns, 3 groups
        with pytest.raises(ValueError, match="do not fit"):
            smallest_k_update(torch.rand(4, 10), 0, 5, torch.zeros(4, 6), torch.zeros(4, 6, dtype=torch.int64))
        with pytest.raises(ValueError, match="do not fit"):
            smallest_k_update(torch.rand(4, 10, dtype=torch.float64), 0, 5, v, i)


class TestInt8Path:
    """The int8 distance product with its certificate (knn_tiles): lower
    bounds that are bounds, and the float32 path's neighbours."""

    @pytest.fixture
    def int8_from(self, monkeypatch):
        """``int8_from(rows)``: the int8 path from that many library rows, in
        searches of any size (so 256-query blocks), on any CPU (without VNNI
        it is slower, not different)."""
        import asas_torch.classify.knn_tiles as knn_tiles

        monkeypatch.setattr(knn_tiles, "_int8_available", lambda: True)

        def set_rows(rows: int):
            monkeypatch.setattr(knn_tiles, "_INT8_MIN_ROWS", rows)
            monkeypatch.setattr(knn_tiles, "_large", lambda m_rows: True)
            return knn_tiles

        return set_rows

    @staticmethod
    def _float32(q, lib, k, monkeypatch):
        import asas_torch.classify.knn_tiles as knn_tiles

        with monkeypatch.context() as mp:
            mp.setattr(knn_tiles, "_INT8_ENABLED", False)
            return knn_search(q, lib, k)

    def test_lower_bounds_are_bounds_of_every_row(self, int8_from):
        """A 64-row library is one tile of 64 groups, so keeping K' = 64
        bounds keeps every row's: each is at most the row's exact
        ``|l'|^2 - 2 q'.l'`` and equals the docstring's formula in float64."""
        from asas_torch.kernels import lower_bound_update

        knn_tiles = int8_from(1)
        g = torch.Generator().manual_seed(21)
        lib, q = 3 * torch.randn(64, 12, generator=g) + 1, 3 * torch.randn(40, 12, generator=g) + 1
        prepared = knn_tiles.PreparedLibrary(lib)
        quant = prepared.quantised(32)
        assert prepared.n_groups == 64 and quant.tiles.shape == (1, 12, 64)
        centred = q - quant.mean
        a, scale, err = knn_tiles._quantise(centred)
        prod = torch._int_mm(a, quant.tiles[0])
        lo, rows = torch.full((40, 64), float("inf")), torch.zeros(40, 64, dtype=torch.int64)
        lower_bound_update(prod, 0, 64, (scale, centred.norm(dim=1), err), tuple(quant.columns[0]), lo, rows)
        bounds = torch.empty(40, 64, dtype=torch.float64).scatter_(1, rows, lo.double())
        qc, lc = centred.double(), (lib - quant.mean).double()
        exact = (lc * lc).sum(1) - 2 * qc @ lc.T
        q_sq = (qc * qc).sum(1, keepdim=True)
        assert (bounds - quant.rho * q_sq <= exact).all()  # the certified bound
        b, s = knn_tiles._quantise(lc.float())[:2]
        res_l = (lc - b.double() * s.double()[:, None]).norm(dim=1)
        res_q = (qc - a.double() * scale.double()[:, None]).norm(dim=1, keepdim=True)
        formula = ((lc * lc).sum(1) - 2 * (scale.double()[:, None] * s.double() * (a.double() @ b.double().T)
                                             + q_sq.sqrt() * res_l
                                             + res_q * (b.double() * s.double()[:, None]).norm(dim=1)))
        slack = quant.rho * ((q_sq.sqrt() + lc.norm(dim=1)) ** 2 - q_sq)  # folded into the columns
        torch.testing.assert_close(bounds, formula - slack, rtol=1e-5, atol=1e-4)
        # Close enough to prune: within 5 % of the typical squared distance.
        assert ((exact - bounds).max() / (exact + (qc * qc).sum(1, keepdim=True)).mean()) < 0.05

    @pytest.mark.parametrize("threads", [1, 2])
    def test_equals_the_float32_path(self, int8_from, monkeypatch, threads):
        """Gaussian queries, library rows as queries, exact duplicate rows
        (ties: the lower row), several tiles; the int8 kernel really ran
        and few queries fell back."""
        import asas_torch.kernels as kernels

        int8_from(5_000)
        g = torch.Generator().manual_seed(22)
        lib = torch.randn(12_000, 16, generator=g)
        lib[6_000:6_300] = lib[:300]
        q = torch.cat([torch.randn(1_500, 16, generator=g), lib[:40]])
        ref = self._float32(q, lib, 25, monkeypatch)
        calls, update = [], kernels.lower_bound_update
        monkeypatch.setattr(kernels, "lower_bound_update", lambda *a: (calls.append(1), update(*a)))
        fallbacks, fp32 = [], kernels.smallest_k_update
        monkeypatch.setattr(kernels, "smallest_k_update", lambda t, *a: (fallbacks.append(t.shape[0]), fp32(t, *a)))
        before = torch.get_num_threads()
        try:
            torch.set_num_threads(threads)
            got = knn_search(q, lib, 25)
        finally:
            torch.set_num_threads(before)
        assert calls and torch.equal(got[1], ref[1])
        torch.testing.assert_close(got[0], ref[0], rtol=1e-5, atol=1e-5)
        assert sum(fallbacks) / 3 < 0.05 * len(q)  # three tiles per fallen-back query

    def test_every_query_falling_back_gives_the_same_result(self, int8_from, monkeypatch):
        """K' = k leaves the certificate no margin: every query takes the
        float32 path again, and the result is unchanged."""
        knn_tiles = int8_from(1_000)
        g = torch.Generator().manual_seed(23)
        lib, q = torch.randn(3_000, 8, generator=g), torch.randn(300, 8, generator=g)
        ref = self._float32(q, lib, 10, monkeypatch)
        failed = []
        original = knn_tiles._float32_block

        def spy(library, vals, idx):
            failed.append(vals.shape[0])
            return original(library, vals, idx)

        monkeypatch.setattr(knn_tiles, "_candidates", lambda k: k)
        monkeypatch.setattr(knn_tiles, "_float32_block", spy)
        got = knn_search(q, lib, 10)
        assert failed == [300] and torch.equal(got[1], ref[1])

    def test_non_negative_descriptors_equal_float64_brute_force(self, int8_from):
        """HOG-like rows (non-negative, far from the origin: the centring
        matters), exact distances."""
        int8_from(1_000)
        g = torch.Generator().manual_seed(24)
        lib, q = torch.rand(4_000, 24, generator=g), torch.rand(200, 24, generator=g)
        d, i = knn_search(q, lib, 10)
        rd, ri = _brute64(q, lib, 10)
        assert torch.equal(i, ri)
        np.testing.assert_allclose(d.numpy(), rd.numpy(), rtol=1e-5)

    def test_awkward_inputs_equal_float64_brute_force(self, int8_from, monkeypatch):
        """A query at the library mean but for 1e-44 (its scale would
        underflow), a library with one row 100x the others (the slack is
        per row: the other queries still certify), and a library holding a
        NaN (the float32 path, which never picks that row)."""
        import asas_torch.kernels as kernels

        knn_tiles = int8_from(1_000)
        g = torch.Generator().manual_seed(26)
        lib = torch.randn(3_000, 8, generator=g)
        lib[7] *= 100
        lib[:, 2] = torch.tensor([1.0, -1.0]).repeat(1_500)  # a column of mean exactly 0
        q = torch.cat([torch.randn(400, 8, generator=g), lib.mean(0, keepdim=True)])
        q[-1, 2] = 1e-44  # centred: 1e-44 in one coordinate, 0 elsewhere
        fallbacks, fp32 = [], kernels.smallest_k_update
        monkeypatch.setattr(kernels, "smallest_k_update", lambda t, *a: (fallbacks.append(t.shape[0]), fp32(t, *a)))
        _, i = knn_search(q, lib, 5)
        assert torch.equal(i, _brute64(q, lib, 5)[1])
        assert sum(fallbacks) < 0.05 * len(q)
        lib[5, 3] = float("nan")
        assert knn_tiles.PreparedLibrary(lib).quantised(5) is None
        _, i = knn_search(q[:100], lib, 5)
        assert (i != 5).all() and torch.equal(i, self._float32(q[:100], lib, 5, monkeypatch)[1])

    def test_taken_only_where_it_applies(self, int8_from, monkeypatch):
        knn_tiles = int8_from(1_000)
        lib = torch.randn(2_000, 8)
        assert knn_tiles.PreparedLibrary(lib).quantised(25) is not None
        assert knn_tiles.PreparedLibrary(lib.double()).quantised(25) is None  # float64 stays float64
        assert knn_tiles.PreparedLibrary(lib[:900]).quantised(25) is None  # too small to gain
        assert knn_tiles.PreparedLibrary(lib).quantised(40) is None  # K' = 80 > 64 groups
        monkeypatch.setattr(knn_tiles, "_int8_available", lambda: False)
        assert knn_tiles.PreparedLibrary(lib).quantised(25) is None  # no int8 dot products

    def test_small_searches_keep_the_float32_path(self, monkeypatch):
        """A search of fewer queries than a large search's (the rover's one
        image) does not build the int8 form: it would cost more than it saves."""
        import asas_torch.classify.knn_tiles as knn_tiles

        monkeypatch.setattr(knn_tiles, "_int8_available", lambda: True)
        monkeypatch.setattr(knn_tiles, "_INT8_MIN_ROWS", 1_000)
        prepared = knn_tiles.PreparedLibrary(torch.randn(3_000, 8))
        threads = torch.get_num_threads()
        try:
            torch.set_num_threads(2)
            knn_search(torch.randn(240, 8), prepared, 5)
            assert prepared._quantised is None
            knn_search(torch.randn(2_048, 8), prepared, 5)
            assert prepared._quantised is not None
        finally:
            torch.set_num_threads(threads)

    def test_a_classifier_that_searched_still_pickles(self, int8_from):
        """The int8 form and its lock stay behind; the copy searches alike."""
        import pickle

        int8_from(1_000)
        g = torch.Generator().manual_seed(25)
        clf = KNNClassifier(5).fit(torch.randn(3_000, 8, generator=g), torch.randint(0, 3, (3_000,), generator=g), 3)
        q = torch.randn(50, 8, generator=g)
        before = clf.kneighbors(q, return_distance=False)
        assert clf.prepared_._quantised is not None
        copy = pickle.loads(pickle.dumps(clf))
        assert copy.prepared_._quantised is None
        assert np.array_equal(copy.kneighbors(q, return_distance=False), before)
        old = copy.prepared_  # as pickled before the int8 path: no lock, no int8 form
        state = {k: v for k, v in old.__dict__.items() if k not in ("_lock", "_quantised")}
        revived = type(old).__new__(type(old))
        revived.__setstate__(state)
        assert revived.quantised(5) is not None

    def test_nearest_candidates_sorts_direct_distances_ties_to_the_lower_row(self):
        from asas_torch.kernels import nearest_candidates

        lib = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [3.0, 3.0]])
        q = torch.tensor([[0.9, 0.0], [0.0, 0.0]])
        cand = torch.tensor([[4, 3, 1, 0], [3, 2, 1, 4]])
        d2, out = torch.empty(2, 3), torch.empty(2, 3, dtype=torch.int64)
        nearest_candidates(lib, q, cand, d2, out)
        assert out.tolist() == [[1, 3, 0], [1, 2, 3]]
        torch.testing.assert_close(d2, torch.tensor([[0.01, 0.01, 0.81], [1.0, 1.0, 1.0]]))

    def test_bad_shapes_are_refused(self):
        from asas_torch.kernels import lower_bound_update, nearest_candidates

        v, i = torch.zeros(4, 2), torch.zeros(4, 2, dtype=torch.int64)
        terms, cols = (torch.ones(4),) * 3, (torch.ones(10),) * 4
        with pytest.raises(ValueError, match="do not fit"):
            lower_bound_update(torch.zeros(4, 10, dtype=torch.int32), 0, 3, terms, cols, v, i)  # 10 columns, 3 groups
        with pytest.raises(ValueError, match="do not fit"):
            lower_bound_update(torch.zeros(4, 10), 0, 5, terms, cols, v, i)  # float products
        with pytest.raises(ValueError, match="do not fit"):
            lower_bound_update(torch.zeros(4, 10, dtype=torch.int32), 0, 5, terms, cols[:3], v, i)
        with pytest.raises(ValueError, match="do not fit"):
            nearest_candidates(torch.zeros(5, 2), torch.zeros(4, 3), torch.zeros(4, 3, dtype=torch.int64), v, i)
        with pytest.raises(ValueError, match=r"must lie in \[0, 5\)"):
            nearest_candidates(torch.zeros(5, 2), torch.zeros(4, 2), torch.full((4, 3), 5, dtype=torch.int64), v, i)


class TestVote:
    def test_majority_and_share(self):
        pred, share = vote(torch.tensor([[0, 1, 1, 2, 1]]), 3)
        assert pred.tolist() == [1]
        np.testing.assert_allclose(share[0].numpy(), [0.2, 0.6, 0.2])

    def test_tie_goes_to_nearer_neighbour(self):
        # 2-2 tie between classes 0 and 2; class 2 owns the nearest neighbour.
        assert vote(torch.tensor([[2, 0, 0, 2]]), 3)[0].tolist() == [2]
        assert vote(torch.tensor([[0, 2, 2, 0, 1]]), 3)[0].tolist() == [0]

    def test_classifier_votes_and_confidence(self):
        # Library on a line: three class-0 points near 0, two class-1 points near 10.
        X = torch.tensor([[0.0], [0.5], [1.0], [10.0], [10.5]])
        y = torch.tensor([0, 0, 0, 1, 1])
        clf = KNNClassifier(k=3).fit(X, y)
        pred, conf = clf.predict_with_confidence(torch.tensor([[9.0], [0.2]]))
        assert pred.tolist() == [1, 0]
        np.testing.assert_allclose(conf.numpy(), [2 / 3, 1.0])
        np.testing.assert_allclose(clf.predict_proba(torch.tensor([[9.0]])).numpy(), [[1 / 3, 2 / 3]])
        assert KNNClassifier(k=1).fit(X, y).predict(torch.tensor([[4.0]])).tolist() == [0]

    def test_same_predictions_as_sklearn(self):
        from sklearn.neighbors import KNeighborsClassifier

        rng = np.random.default_rng(1)
        X = rng.standard_normal((600, 32)).astype(np.float32)
        y = rng.integers(0, 3, 600)
        q = rng.standard_normal((400, 32)).astype(np.float32)
        ours = KNNClassifier(k=25).fit(X, y, 3)
        ref = KNeighborsClassifier(25, algorithm="brute").fit(X, y)
        p_ours, p_ref = ours.predict(q), ref.predict(q)
        proba = ref.predict_proba(q)
        # scikit-learn breaks vote ties by the lower class index, we by the
        # nearer neighbour: compare where the top vote is unique.
        top = np.sort(proba, 1)
        untied = top[:, -1] > top[:, -2]
        assert untied.sum() > 300
        assert (p_ours[untied] == p_ref[untied]).all()
        np.testing.assert_allclose(ours.predict_proba(q), proba, atol=1e-6)
        assert isinstance(p_ours, np.ndarray)

    def test_loo_neighbours_skip_self_and_group(self):
        X = torch.tensor([[0.0], [0.1], [0.2], [5.0]])
        assert loo_neighbors(X, 1)[:, 0].tolist() == [1, 0, 1, 2]
        groups = torch.tensor([0, 0, 1, 1])
        assert loo_neighbors(X, 1, groups)[:, 0].tolist() == [2, 2, 1, 1]


class TestIntensityThresholding:
    def test_fixed_rule_on_hand_made_intensities(self):
        pred = torch.tensor([2, 2, 2, 0, 1])  # 0 sand, 1 bedrock, 2 gravel
        inten = torch.tensor([0.70, 0.50, 0.57, 0.90, 0.10])
        out = IntensityThresholder([(2, 1, 0.56)], "fixed").fit(inten, pred).transform(pred, inten)
        assert out.tolist() == [1, 2, 1, 0, 1]

    def test_fixed_none_means_thesis_value(self):
        it = IntensityThresholder([(2, 1, None)], "fixed").fit(torch.zeros(1), torch.zeros(1, dtype=torch.long))
        assert it.thresholds_ == [pytest.approx(1400 / 2500)]

    def test_rules_do_not_chain(self):
        out = apply_rules(torch.tensor([0, 1]), torch.tensor([0.9, 0.9]), [(0, 1, 0.5), (1, 2, 0.5)])
        assert out.tolist() == [1, 2]

    def test_youden_threshold(self):
        assert learn_threshold([0.1, 0.2, 0.3, 0.6, 0.7], [0, 0, 0, 1, 1], 0, 1) == pytest.approx(0.45)
        assert learn_threshold([0.6, 0.7, 0.1], [0, 0, 1], 0, 1) == float("inf")  # target darker

    def test_loo_threshold_gain(self):
        # Predicted source (0): true labels by intensity 0.9 t, 0.8 t, 0.7 s, 0.6 t, 0.2 s.
        x = [0.9, 0.8, 0.7, 0.6, 0.2]
        y = [1, 1, 0, 1, 0]
        p = [0, 0, 0, 0, 0]
        # n_t = 3, n_s = 2: prefix gains 1/3, 2/3, 1/6, 1/2, 0 -> best after 0.8.
        assert learn_threshold_from_predictions(x, y, p, 0, 1) == pytest.approx(0.75)
        assert learn_threshold_from_predictions([0.9, 0.2], [0, 1], [0, 0], 0, 1) == float("inf")

    def test_adaptive_moves_with_the_library(self):
        it = IntensityThresholder([(0, 1, None)], "adaptive", "youden")
        t1 = it.fit(torch.tensor([0.2, 0.3, 0.6, 0.7]), torch.tensor([0, 0, 1, 1])).thresholds_[0]
        t2 = it.fit(torch.tensor([0.2, 0.3, 0.8, 0.9]), torch.tensor([0, 0, 1, 1])).thresholds_[0]
        assert t1 == pytest.approx(0.45) and t2 == pytest.approx(0.55)


class TestSelectionAndMetrics:
    def test_grouped_folds_keep_groups_whole(self):
        groups = [f"g{i // 10}" for i in range(100)]
        labels = np.arange(100) % 3
        folds = grouped_folds(groups, labels, 5)
        seen = []
        for tr, te in folds:
            assert not {groups[i] for i in tr} & {groups[i] for i in te}
            seen.extend(te.tolist())
        assert sorted(seen) == list(range(100))
        with pytest.raises(ValueError, match="at least 5 groups"):
            grouped_folds(["a", "b"], [0, 1], 5)

    def test_select_k_prefers_large_k_on_noisy_labels(self):
        rng = np.random.default_rng(0)
        n = 600
        y = rng.integers(0, 2, n)
        X = (y[:, None] * 1.0 + rng.normal(0, 0.8, (n, 2))).astype(np.float32)
        flip = rng.random(n) < 0.2  # label noise: k = 1 copies it, large k averages it out
        y_noisy = np.where(flip, 1 - y, y)
        groups = [f"s{i % 12}" for i in range(n)]
        best, scores = select_k(X, y_noisy, groups, ks=(1, 25), n_splits=4)
        assert best == 25 and scores[25] > scores[1] + 0.05

    def test_metrics_with_absent_class(self):
        c = confusion_matrix([0, 0, 1, 1, 1], [0, 1, 1, 1, 0], 3)
        assert c.tolist() == [[1, 1, 0], [1, 2, 0], [0, 0, 0]]
        assert per_class_accuracy(c) == [0.5, pytest.approx(2 / 3), None]
        s = summarize(c, ["a", "b", "c"], seconds=2.0)
        assert s["per_class"]["c"] is None
        assert s["average"] == pytest.approx((0.5 + 2 / 3) / 2) and s["minimum"] == 0.5
        assert s["n_test"] == {"a": 2, "b": 3, "c": 0} and s["cells_per_s"] == 2.5


def test_svm_separates_blobs():
    rng = np.random.default_rng(0)
    X = np.concatenate([rng.normal(m, 0.3, (50, 4)) for m in (0, 2, 4)]).astype(np.float32)
    y = np.repeat([0, 1, 2], 50)
    svm = SVMClassifier().fit(torch.from_numpy(X), torch.from_numpy(y))
    pred, conf = svm.predict_with_confidence(torch.from_numpy(X))
    assert (pred.numpy() == y).mean() > 0.97
    proba = svm.predict_proba(torch.from_numpy(X)).numpy()
    np.testing.assert_allclose(proba.sum(1), 1.0, atol=1e-5)
    assert (proba.argmax(1) == pred.numpy()).mean() > 0.95
    with pytest.raises(ValueError, match="svm kernel"):
        SVMClassifier(kernel="tree").fit(X, y)


class TestKNNScikitLearnContract:
    """KNNClassifier is a BaseEstimator / ClassifierMixin: clone, get_params /
    set_params, cross_val_score and GridSearchCV work and give what a loop
    over the same folds gives."""

    @staticmethod
    def _data(seed=0):
        rng = np.random.default_rng(seed)
        y = np.repeat(np.arange(3), 40)
        X = rng.normal(size=(120, 5)) + 0.9 * y[:, None]
        flip = rng.random(120) < 0.15  # label noise, so k matters
        return X.astype(np.float32), np.where(flip, (y + 1) % 3, y)

    def test_params_and_clone(self):
        from sklearn.base import BaseEstimator, clone, is_classifier

        clf = KNNClassifier(k=7, chunk_size=33, proba_weights="distance")
        assert isinstance(clf, BaseEstimator) and is_classifier(clf)
        assert clf.get_params() == {"k": 7, "chunk_size": 33, "proba_weights": "distance", "class_weight": None}
        X, y = self._data()
        fitted = clf.fit(X, y)
        twin = clone(fitted)
        assert twin.get_params() == clf.get_params() and not hasattr(twin, "X_")
        assert twin.set_params(k=3) is twin and twin.k == 3 and clf.k == 7
        # Parameters are stored verbatim and checked in fit.
        bad = KNNClassifier(k=0)
        assert bad.k == 0
        with pytest.raises(ValueError, match="k: must be a positive integer, got 0"):
            bad.fit(X, y)
        with pytest.raises(ValueError, match="proba_weights: 'cosine' is not one of uniform, distance"):
            KNNClassifier(proba_weights="cosine").fit(X, y)

    def test_cross_val_score_matches_a_manual_loop(self):
        from sklearn.model_selection import StratifiedKFold, cross_val_score

        X, y = self._data(1)
        cv = StratifiedKFold(4, shuffle=True, random_state=0)
        scores = cross_val_score(KNNClassifier(k=5), X, y, cv=cv)
        manual = [float((KNNClassifier(k=5).fit(X[tr], y[tr]).predict(X[te]) == y[te]).mean())
                  for tr, te in cv.split(X, y)]
        np.testing.assert_allclose(scores, manual)
        assert 0.5 < scores.mean() < 1.0

    def test_grid_search_over_k_matches_a_manual_loop(self):
        from sklearn.model_selection import GridSearchCV, StratifiedKFold

        X, y = self._data(2)
        cv = StratifiedKFold(3, shuffle=True, random_state=1)
        ks = [1, 5, 15]
        gs = GridSearchCV(KNNClassifier(), {"k": ks}, cv=cv).fit(X, y)
        mean = {k: np.mean([(KNNClassifier(k=k).fit(X[tr], y[tr]).predict(X[te]) == y[te]).mean()
                            for tr, te in cv.split(X, y)]) for k in ks}
        np.testing.assert_allclose(gs.cv_results_["mean_test_score"], [mean[k] for k in ks])
        assert gs.best_params_ == {"k": max(ks, key=lambda k: (mean[k], -ks.index(k)))}
        assert mean[15] > mean[1]  # the label noise makes k = 1 the worst
        assert np.array_equal(gs.predict(X), KNNClassifier(k=gs.best_params_["k"]).fit(X, y).predict(X))
