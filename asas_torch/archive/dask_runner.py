"""Archive runs on a Dask cluster (``pip install -e ".[dask]"``).

Each partition is one task, :func:`~asas_torch.archive.engine.run_partition`,
the same function the local runners call. The settings (the library, or
the CNN model, included) are scattered to every worker once; a worker builds its engine
from them once and then classifies partition after partition, writing each
part file itself (the output folder must be on storage that every worker
and this process see: a shared filesystem on a cluster). Only small
:class:`~asas_torch.archive.engine.PartitionReport` s come back.

A worker that dies takes its running task with it; the scheduler runs the
task again elsewhere (``retries`` more times when the task itself fails).
A re-run writes the same part name with the same rows, so every product is
still counted once.

``make_client("local:4")`` starts a ``distributed.LocalCluster`` of four
single-threaded worker processes; ``make_client("tcp://host:8786")`` joins a
running scheduler (``dask scheduler`` / ``dask worker``, or dask-jobqueue on
a SLURM / PBS cluster).
"""

from __future__ import annotations

import re
from typing import Callable

import dataclasses

from .engine import ArchiveSettings, Partition, PartitionReport, run_partition, tune_malloc

__all__ = ["make_client", "run_on_dask", "parse_dask_spec", "warm_workers"]

#: Task retries on failure (a dead worker's task is rescheduled anyway).
RETRIES = 3


def parse_dask_spec(spec: str) -> tuple[str, int | str]:
    """``("local", n)`` for ``local`` / ``local:N``, ``("address", spec)`` for
    a scheduler address (``tcp://``, ``tls://``, ``ws://``, ``inproc://``)."""
    text = spec.strip()
    m = re.fullmatch(r"local(?::(\d+))?", text)
    if m:
        from asas_torch.machine import default_workers

        n = int(m.group(1)) if m.group(1) else max(1, default_workers())
        if n < 1:
            raise ValueError(f"--dask {spec}: a local cluster needs at least one worker")
        return "local", n
    if re.fullmatch(r"(tcp|tls|ws|wss|inproc|ucx)://\S+", text):
        return "address", text
    raise ValueError(f"--dask {spec!r}: expected local, local:N or a scheduler address such as tcp://HOST:8786")


def _warm() -> bool:
    # Imports torch and the package and loads the compiled HOG kernels: a
    # fresh worker process pays about 2 s for it on its first task otherwise.
    tune_malloc()
    import torch

    from asas_torch.archive import engine  # noqa: F401
    from asas_torch.descriptors.hog import HOG

    with torch.no_grad():
        HOG()(torch.rand(4, 1, 50, 50))
    return True


def warm_workers(client) -> None:
    """Get every worker of ``client`` ready to classify (imports, compiled
    kernels), so that the first partitions run at full speed. ``make_client``
    does it; call it yourself on a client you made."""
    client.run(_warm)


def make_client(spec: str):
    """A ``distributed.Client`` for a ``--dask`` spec (see the module docstring);
    close it (and its cluster) with ``client.close()`` /
    ``client.cluster.close()``."""
    kind, value = parse_dask_spec(spec)
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ValueError('--dask needs the Dask extra: pip install -e ".[dask]"') from None
    if kind == "local":
        # Loopback only; the scheduler's HTTP server on a free port (":8787" may be taken).
        cluster = LocalCluster(n_workers=int(value), threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=":0")
        client = Client(cluster)
    else:
        try:
            client = Client(value, timeout="30s")
        except OSError as exc:
            raise ValueError(f"--dask {value}: cannot reach the scheduler ({exc})") from None
    warm_workers(client)
    return client


def run_on_dask(client, partitions: list[Partition], settings: ArchiveSettings,
                on_report: Callable[[PartitionReport], None]) -> None:
    """Run every partition on ``client``'s cluster; ``on_report`` is called
    here, in completion order, with each partition's report."""
    from distributed import as_completed

    # Each worker's engine also tunes its allocator (see engine.tune_malloc),
    # a worker restarted mid-run included.
    shared = client.scatter(dataclasses.replace(settings, tune_malloc=True), broadcast=True)
    futures = [client.submit(run_partition, p, shared, key=f"asas-partition-{p.part_id}", retries=RETRIES,
                             pure=False) for p in partitions]
    try:
        for fut in as_completed(futures):
            on_report(fut.result())
    finally:
        for fut in futures:
            fut.release()
        shared.release()
