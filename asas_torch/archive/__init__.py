"""Archive classification: products read as they come, classified in
partitions on this machine or a Dask cluster, rows written as Parquet parts.

- :mod:`.products`: the one dataset of products (read, check, tile);
- :mod:`.engine`: :func:`run_partition`, the one way a batch is classified;
- :mod:`.writers`: part files, resume state, summary, skipped list;
- :mod:`.runner`: :func:`classify_archive` (lock, resume, dispatch);
- :mod:`.dask_runner`: the same partitions as Dask tasks.
"""

from .engine import ArchiveSettings, Partition, PartitionReport, classify_products, run_partition
from .runner import ArchiveSummary, classify_archive, default_workers, plan_partitions, run_settings
from .writers import CELL_SCHEMA

__all__ = ["classify_archive", "ArchiveSummary", "ArchiveSettings", "Partition", "PartitionReport",
           "classify_products", "run_partition", "plan_partitions", "default_workers", "run_settings",
           "CELL_SCHEMA"]
