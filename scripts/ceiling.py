"""The machine's ceilings and each stage's cost as run: one definition for
``scripts/roofline.py`` and the benchmarks (``bench_descriptors.py``,
``bench_knn.py``), so that every page reports the same fraction of the roof.

- :func:`measure_ceilings`: dense float32 GEMM FLOP/s (``torch.mm``, all
  torch threads), int8 GEMM operations/s (``torch._int_mm``: the roof of the
  k-NN's int8 path) and memory bandwidth (numpy copy and triad over arrays far
  larger than the caches, STREAM style), measured in the calling run;
- :func:`descriptor_cost` / :func:`knn_cost`: FLOPs per cell (from
  :func:`asas_torch.descriptors.complexity.implemented_ops`) and bytes per
  cell (an estimate of the arrays each pass reads and writes, stated in the
  returned note);
- :func:`roof_fraction`: the achieved share of the ceiling that bounds a
  stage at its arithmetic intensity, ``min(peak, bandwidth x intensity)``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

__all__ = ["best_rate", "gemm_flops", "int8_gemm_ops", "memory_bandwidth", "measure_ceilings", "measure_ceilings_apart", "descriptor_cost", "knn_cost", "roof_peak",
           "roof_fraction"]

F4 = 4  # bytes per float32


def best_rate(fn, units: float, repeats: int = 3) -> float:
    """``units`` per second of ``fn()``, best of ``repeats`` after a warm-up."""
    fn()
    best = 0.0
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = max(best, units / (time.perf_counter() - t))
    return best


def gemm_flops(n: int = 2048, repeats: int = 5) -> float:
    """FLOP/s of an ``n x n`` float32 ``torch.mm``."""
    import torch

    a, b = torch.rand(n, n), torch.rand(n, n)
    return best_rate(lambda: torch.mm(a, b), 2.0 * n**3, repeats)


def int8_gemm_ops(n: int = 2048, repeats: int = 5) -> float | None:
    """Multiply-add operations/s (2 per multiply-add, as FLOPs count) of an
    ``n x n`` int8 ``torch._int_mm`` (int32 sums); None where torch has none."""
    import torch

    a = torch.randint(-127, 128, (n, n), dtype=torch.int8)
    try:
        torch._int_mm(a, a)
    except (AttributeError, RuntimeError):
        return None
    return best_rate(lambda: torch._int_mm(a, a), 2.0 * n**3, repeats)


def memory_bandwidth(mb: int = 512, repeats: int = 5) -> dict:
    """Bytes moved per second: copy (read + write) and triad (2 reads + write)."""
    n = mb * 2**20 // 8
    a, b, c = np.ones(n), np.ones(n), np.ones(n)
    copy = best_rate(lambda: np.copyto(b, a), 2.0 * 8 * n, repeats)

    def triad():
        np.multiply(c, 3.0, out=a)
        np.add(a, b, out=a)

    # numpy's triad is two passes: c -> a, then a + b -> a (5 array passes).
    tri = best_rate(triad, 5.0 * 8 * n, repeats)
    return {"copy": copy, "triad": tri, "best": max(copy, tri)}


def measure_ceilings(quick: bool = False) -> dict:
    """``{"peak": FLOP/s, "int8_peak": operations/s or None, "bandwidth": B/s,
    "copy", "triad", "stream_mb", "gemm_n"}``."""
    mb, n = (128, 1024) if quick else (512, 2048)
    bw = memory_bandwidth(mb, 3 if quick else 5)
    return {"peak": gemm_flops(n, 3 if quick else 5), "int8_peak": int8_gemm_ops(n, 3 if quick else 5),
            "bandwidth": bw["best"],
            "copy": bw["copy"], "triad": bw["triad"], "stream_mb": mb, "gemm_n": n}


def measure_ceilings_apart(quick: bool = False) -> dict:
    """:func:`measure_ceilings` in a child process, so that the bandwidth
    test's arrays (1.5 GB in full mode) never count in the caller's peak RSS
    (nor in that of the workers it spawns later, which inherit it)."""
    import json
    import subprocess
    import sys

    code = ("import json, sys; sys.path.insert(0, sys.argv[1]); from ceiling import measure_ceilings; "
            "print(json.dumps(measure_ceilings(sys.argv[2] == '1')))")
    here = str(Path(__file__).resolve().parent)
    res = subprocess.run([sys.executable, "-c", code, here, "1" if quick else "0"], capture_output=True, text=True,
                         check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def descriptor_cost(module, cell_size: int = 50) -> dict:
    """``{"flops", "bytes", "note"}`` per cell of a descriptor module as run."""
    from asas_torch.descriptors.complexity import implemented_ops

    cell_bytes = cell_size * cell_size * F4
    out_bytes = module.out_dim * F4
    path, bank = (module.mr8.fused_path(cell_size, cell_size, module.filtering) if module.name == "textons"
                  else (None, None))
    if module.name == "hog":
        moved = cell_bytes + out_bytes
        note = "input and output (the resize's two banded passes stay in cache)"
    elif path == "parity":
        # the spectra products, the first GEMM pass and the parts (the sub-batch buffers): written once, read once
        moved = cell_bytes + 2 * bank.bytes_per_cell() + out_bytes
        note = "input; the spectra products, first GEMM pass and parts, each written and read once; output"
    else:
        # the responses as run: every filter's output written once and read once
        n_out = module.mr8.kernels.shape[0] if module.name == "textons" else module.out_dim
        moved = cell_bytes + 2 * n_out * cell_bytes + out_bytes
        note = "input, every filter response written and read once, output"
    return {"flops": float(implemented_ops(module, cell_size)), "bytes": float(moved), "note": note}


def knn_cost(n_library: int, dim: int = 32, block: int | None = None, int8: bool | None = None,
             n_queries: int | None = None) -> dict:
    """``{"flops", "bytes", "note", "path", "peak_key"}`` per query of the
    exact k-NN search (k = 25) as run: per block of ``block`` queries
    (default: the block of a search of many queries,
    ``knn_tiles._LARGE_BLOCK_ROWS``, as the benchmarks run it), each library
    tile's distance product and the running merge read the tile while its
    distances stay in cache (:mod:`asas_torch.classify.knn_tiles`), so memory
    traffic is the query and the library once per block.

    ``int8`` (default: the path this machine takes for that library,
    searched by ``n_queries`` at once if given): the
    product in int8 operations, whose roof is ``ceilings[peak_key]`` =
    ``"int8_peak"``; the library read as int8 rows and four float32 terms per
    row, and the ``K'`` candidates' float32 rows gathered per query; the
    lower bounds and the merge as 10 operations per row. Else the float32
    product and ``"peak"``."""
    from asas_torch.classify import knn_tiles

    if block is None:  # the search's own rule: large searches take the large blocks
        large = n_queries is None or knn_tiles._large(n_queries)
        block = knn_tiles._LARGE_BLOCK_ROWS if large else knn_tiles._BLOCK_ROWS
    k = 25  # the neighbours of every k-NN benchmark
    if int8 is None:
        int8 = knn_tiles.takes_int8(n_library, dim, k, n_queries=n_queries)
    if int8:
        kp = knn_tiles._candidates(k)
        return {"flops": 2.0 * dim * n_library + 10.0 * n_library, "path": "int8", "peak_key": "int8_peak",
                "bytes": dim * F4 + n_library * (dim + 4 * F4) / block + kp * dim * F4,
                "note": f"query, the int8 library and its four terms per row once per {block}-query block, "
                        f"the {kp} candidates' rows"}
    flops = 2.0 * dim * n_library + 3.0 * n_library  # distance GEMM + norms and the merge's comparisons
    moved = dim * F4 + n_library * dim * F4 / block
    return {"flops": flops, "bytes": moved, "path": "float32", "peak_key": "peak",
            "note": f"query, the library once per {block}-query block (the distance tile stays in cache)"}


def roof_peak(peak_key: str, peak: float, int8_peak: float | None = None) -> float:
    """The compute roof of a cost's ``peak_key``: the int8 GEMM's for the
    k-NN's int8 path, the float32 GEMM's otherwise (and where the int8 one
    was not measured)."""
    return int8_peak if peak_key == "int8_peak" and int8_peak else peak


def roof_fraction(flops: float | None, moved: float, per_s: float, peak: float, bandwidth: float) -> dict:
    """Achieved GFLOP/s, GB/s and the share of the bounding ceiling
    (``bound``: "bandwidth" for a stage without FLOPs, else the roof)."""
    gbs = moved * per_s / 1e9
    if flops is None:
        return {"gflops": None, "gbs": gbs, "intensity": None, "fraction": gbs * 1e9 / bandwidth,
                "bound": "bandwidth"}
    intensity = flops / moved
    gfs = flops * per_s / 1e9
    roof = min(peak, bandwidth * intensity)
    return {"gflops": gfs, "gbs": gbs, "intensity": intensity, "fraction": gfs * 1e9 / roof,
            "bound": "GEMM peak" if roof == peak else "bandwidth"}
