"""The terrain library: labelled descriptors the classifiers compare against.

:class:`TerrainLibrary` holds descriptors ``(N, D)``, labels ``(N,)`` and cell
intensities ``(N,)`` as tensor buffers (torchmetrics style: declared once,
carried by ``state_dict``), plus what is needed to describe a new image the
same way: the descriptor's config and its learned state (the texton
dictionary), the reference mean intensity that images are normalised to, the
class names, and provenance (what data built it).

It doubles as the exteroceptive FIFO library of the thesis's 5.2.1 proposal:
with a per-class ``capacity``, :meth:`add` appends newly labelled cells and
evicts the oldest of each class beyond it, in one pass over the buffers
(rows stay in insertion order, newest last). Every change bumps
:attr:`version`, which classifiers watch to re-learn adaptive IT thresholds.

``library.to(device)`` moves the tensors (an ``nn.Module``'s buffers); added
cells join them on that device, and :meth:`save` writes CPU copies.

Saved files are checked checkpoints (:mod:`asas_torch.checkpoint_io`):
``torch.save`` dicts with ``format = "asas-terrain-library"`` and
``format_version`` 3, a content SHA-256 over every tensor and field and a
file SHA-256 trailer; they load with ``weights_only=True`` and any flipped
byte is refused with :class:`LibraryError` naming the file. Version 3 only
changes what a descriptor config without ``hog_mirror`` means (today's
default; before it, no mirror symmetry: :func:`migrate_descriptor_config`).
Version-1 files (no checksums) still load, with an
:class:`~asas_torch.checkpoint_io.UncheckedCheckpointWarning`; re-save them
(``TerrainLibrary.load(p).save(p)``) to add the checksums.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

__all__ = ["LibraryError", "KLargerThanLibraryWarning", "TerrainLibrary", "FORMAT", "FORMAT_VERSION", "file_sha256",
           "migrate_descriptor_config"]

FORMAT = "asas-terrain-library"
FORMAT_VERSION = 3
#: Versions this code reads (1: before checksums, loaded with a warning).
READABLE_VERSIONS = (1, 2, 3)


class LibraryError(ValueError):
    """A library file is missing, damaged, of another format, or does not
    match the descriptor config it is used with."""


class KLargerThanLibraryWarning(UserWarning):
    """k-NN was asked for more neighbours than the library (or a class) holds."""


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file (the provenance hash of a manifest)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _config_dict(config: Any) -> dict | None:
    if config is None:
        return None
    if isinstance(config, dict):
        return dict(config)
    import dataclasses

    if dataclasses.is_dataclass(config):
        return dataclasses.asdict(config)
    raise ValueError(f"descriptor_config: expected a dataclass or dict, got {type(config).__name__}")


def migrate_descriptor_config(cfg: dict | None, where: str = "library",
                              format_version: int = FORMAT_VERSION) -> dict | None:
    """A stored descriptor config in today's fields (the one migration of them).

    Fields that were added later take the value that every library stored
    before them was built with.

    ``mode`` ("cell" or "dense") was removed with dense mode (issue 13,
    ``docs/descriptors.md``, "Whole images: per-cell only"). Every library written
    before then stores ``mode: "cell"``, which is what a descriptor does now:
    the field is dropped. Any other value names features no descriptor can
    compute any more, so the library is refused.

    ``hog_mirror`` came with issue 12's new HOG defaults and library
    ``format_version`` 3: a library written before (``format_version`` < 3)
    was built without mirror symmetry, so a config of one that lacks the
    field reads as ``False``; from version 3 on a missing field means the
    default, as in any config. (``scales`` needs no such rule: the stored
    configs of ``build`` name every field.)

    Raises:
        LibraryError: ``mode`` is anything but ``"cell"``.
    """
    if not cfg:
        return cfg
    if format_version < 3 and "hog_mirror" not in cfg:
        cfg = {**cfg, "hog_mirror": False}
    if "mode" not in cfg:
        return cfg
    cfg = dict(cfg)
    mode = cfg.pop("mode")
    if mode != "cell":
        raise LibraryError(
            f"{where}: descriptor_config.mode={mode!r}: dense mode was removed (issue 13; see "
            f"docs/descriptors.md), only per-cell ('cell') libraries can be read; rebuild the library "
            f"with `asas library build`"
        )
    return cfg


#: Descriptor fields that change no descriptor value (only speed / batching).
_NEUTRAL_FIELDS = {"chunk_size"}


def _canonical(cfg: dict | None) -> dict:
    """The config as the descriptor module reports it (fields a descriptor
    ignores, e.g. GIST's wavelength for HOG, drop to their defaults)."""
    if not cfg:
        return {}
    try:
        import dataclasses

        from asas_torch.descriptors.registry import build_descriptor

        return dataclasses.asdict(build_descriptor(dict(cfg)).config)
    except Exception:  # unknown/old fields: compare as written
        return dict(cfg)


def config_differences(a: dict | None, b: dict | None) -> list[str]:
    """Fields (other than speed-only ones) on which two descriptor configs differ."""
    a, b = _canonical(a), _canonical(b)
    keys = sorted((set(a) | set(b)) - _NEUTRAL_FIELDS)
    return [f"{k}: {a.get(k)!r} vs {b.get(k)!r}" for k in keys if a.get(k) != b.get(k)]


class TerrainLibrary(nn.Module):
    """Labelled descriptors with their intensities (and a FIFO per class).

    Args:
        descriptors: ``(N, D)`` float descriptors.
        labels: ``(N,)`` class indices into ``classes``.
        intensities: ``(N,)`` mean cell intensity after normalisation.
        classes: class names.
        descriptor_config: the :class:`~asas_torch.config.DescriptorConfig`
            (or its dict) the descriptors were made with.
        descriptor_state: the descriptor's ``state_dict`` (the texton
            dictionary for textons; may be empty).
        reference_mean: the mean intensity images are normalised to.
        provenance: JSON-able dict naming the data it was built from.
        capacity: per-class FIFO capacity (0: unbounded).
        preprocess_config: the :class:`~asas_torch.config.PreprocessConfig`
            (or dict) its cells were cut and normalised with; new images must
            be tiled the same way (cell size, normalisation).
        groups: optional ``(N,)`` source-image ids (``-1``: unknown), so
            adaptive IT can learn from leave-one-scene-out predictions.

    Example:
        >>> lib = TerrainLibrary(torch.zeros(2, 32), torch.tensor([0, 1]), torch.tensor([0.3, 0.6]),
        ...                      ["sand", "bedrock"])
        >>> lib.counts()
        {'sand': 1, 'bedrock': 1}
    """

    def __init__(
        self,
        descriptors: Any,
        labels: Any,
        intensities: Any,
        classes: Sequence[str],
        descriptor_config: Any = None,
        descriptor_state: dict | None = None,
        reference_mean: float | None = None,
        provenance: dict | None = None,
        capacity: int = 0,
        preprocess_config: Any = None,
        groups: Any = None,
    ):
        super().__init__()
        d = torch.as_tensor(np.asarray(descriptors) if not isinstance(descriptors, torch.Tensor) else descriptors)
        d = d.detach().to(torch.float32)
        y = torch.as_tensor(labels).detach().to(torch.int64).reshape(-1)
        it = torch.as_tensor(intensities).detach().to(torch.float32).reshape(-1)
        self.classes = [str(c) for c in classes]
        self._check(d, y, it, "TerrainLibrary")
        if capacity < 0:
            raise ValueError(f"capacity: must be >= 0 (0 = unbounded), got {capacity}")
        self.register_buffer("descriptors", d.contiguous(), persistent=True)
        self.register_buffer("labels", y, persistent=True)
        self.register_buffer("intensities", it, persistent=True)
        # Insertion order (a global counter), so FIFO eviction knows the oldest.
        self.register_buffer("order", torch.arange(d.shape[0], dtype=torch.int64), persistent=True)
        g = torch.full((d.shape[0],), -1, dtype=torch.int64) if groups is None else torch.as_tensor(groups)
        g = g.to(torch.int64).reshape(-1)
        if g.shape[0] != d.shape[0]:
            raise ValueError(f"TerrainLibrary: {g.shape[0]} group ids for {d.shape[0]} descriptors")
        self.register_buffer("groups", g, persistent=True)
        self.preprocess_config = _config_dict(preprocess_config)
        self.descriptor_config = migrate_descriptor_config(_config_dict(descriptor_config), "TerrainLibrary")
        self.descriptor_state = {k: v.detach().clone() for k, v in (descriptor_state or {}).items()}
        self.reference_mean = None if reference_mean is None else float(reference_mean)
        self.provenance = dict(provenance or {})
        self.capacity = int(capacity)
        self._next = int(d.shape[0])
        #: Bumped on every change; classifiers re-fit when it moves.
        self.version = 0
        if self.capacity:
            self._evict()

    # ------------------------------------------------------------------ checks
    def _check(self, d: torch.Tensor, y: torch.Tensor, it: torch.Tensor, where: str) -> None:
        if d.ndim != 2:
            raise ValueError(f"{where}: descriptors must be (N, D), got shape {tuple(d.shape)}")
        if y.shape[0] != d.shape[0] or it.shape[0] != d.shape[0]:
            raise ValueError(
                f"{where}: {d.shape[0]} descriptors but {y.shape[0]} labels and {it.shape[0]} intensities"
            )
        if not self.classes:
            raise ValueError(f"{where}: classes must name at least one class")
        if len(set(self.classes)) != len(self.classes):
            raise ValueError(f"{where}: duplicate class names in {self.classes}")
        if y.numel() and (int(y.min()) < 0 or int(y.max()) >= len(self.classes)):
            raise ValueError(
                f"{where}: labels must lie in [0, {len(self.classes)}) for classes {self.classes}, "
                f"got [{int(y.min())}, {int(y.max())}]"
            )
        if not torch.isfinite(d).all() or not torch.isfinite(it).all():
            raise ValueError(f"{where}: descriptors or intensities contain NaN or inf")

    # ------------------------------------------------------------------- views
    def __len__(self) -> int:
        return int(self.descriptors.shape[0])

    @property
    def dim(self) -> int:
        return int(self.descriptors.shape[1])

    def counts(self) -> dict[str, int]:
        """Cells per class."""
        return dict(zip(self.classes, torch.bincount(self.labels, minlength=len(self.classes)).tolist()))

    def check_k(self, k: int) -> int:
        """The neighbours a k-NN can use: ``k``, or the library size with a
        :class:`KLargerThanLibraryWarning` when ``k`` exceeds it (the vote
        then covers the whole library, which is rarely what was meant)."""
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ValueError(f"k: expected a positive integer, got {k!r}")
        if k > len(self):
            import warnings

            warnings.warn(
                f"k = {k} is larger than the library ({len(self)} cells: {self.counts()}); "
                f"the k-NN uses all {len(self)}",
                KLargerThanLibraryWarning,
                stacklevel=3,
            )
            return len(self)
        return int(k)

    def class_index(self, name: str) -> int:
        """Index of class ``name`` (error lists the classes)."""
        if name not in self.classes:
            raise ValueError(f"class {name!r} is not in the library; classes: {', '.join(self.classes)}")
        return self.classes.index(name)

    # ------------------------------------------------------------------- FIFO
    def add(self, descriptors: Any, labels: Any, intensities: Any, groups: Any = None) -> "TerrainLibrary":
        """Append labelled cells; with a capacity, evict each class's oldest.

        Args:
            descriptors: ``(B, D)``; labels: ``(B,)`` class indices (or names);
            intensities: ``(B,)``; groups: optional ``(B,)`` source-image ids.

        Returns:
            self (its :attr:`version` bumped).
        """
        dev = self.descriptors.device  # new cells join the library where it lives
        d = torch.as_tensor(descriptors).detach().to(dev, torch.float32)
        if d.ndim == 1:
            d = d.unsqueeze(0)
        if isinstance(labels, (list, tuple)) and labels and isinstance(labels[0], str):
            labels = [self.class_index(n) for n in labels]
        y = torch.as_tensor(labels).detach().to(dev, torch.int64).reshape(-1)
        it = torch.as_tensor(intensities).detach().to(dev, torch.float32).reshape(-1)
        self._check(d, y, it, "TerrainLibrary.add")
        if d.shape[0] and d.shape[1] != self.dim and len(self):
            raise ValueError(f"TerrainLibrary.add: descriptors have {d.shape[1]} columns, the library {self.dim}")
        new_order = torch.arange(self._next, self._next + d.shape[0], dtype=torch.int64, device=dev)
        g = torch.full((d.shape[0],), -1, dtype=torch.int64) if groups is None else torch.as_tensor(groups)
        g = g.to(dev, torch.int64).reshape(-1)
        if g.shape[0] != d.shape[0]:
            raise ValueError(f"TerrainLibrary.add: {g.shape[0]} group ids for {d.shape[0]} descriptors")
        self._next += int(d.shape[0])
        if self.capacity and len(self):
            self._append_evicting(d, y, it, g, new_order)
        else:
            self.descriptors = torch.cat([self.descriptors, d]) if len(self) else d.contiguous()
            self.labels = torch.cat([self.labels, y])
            self.intensities = torch.cat([self.intensities, it])
            self.order = torch.cat([self.order, new_order])
            self.groups = torch.cat([self.groups, g])
            if self.capacity:
                self._evict()
        self.version += 1
        return self

    def _fifo_tensors(self) -> tuple:
        return self.descriptors, self.labels, self.intensities, self.order, self.groups

    def _append_evicting(self, d, y, it, g, new_order) -> None:
        """Append a batch to a library with a capacity, evicting in the same
        pass. Rows are in insertion order, so each class's oldest are its
        first rows, and every buffer is written once: the rows up to the
        last evicted one without the evicted, the rest as it is (a plain
        copy), the batch's kept cells."""
        batch = (d, y, it, new_order, g)
        if not bool((self.order[1:] > self.order[:-1]).all()):  # not in insertion order: the general way
            self.descriptors, self.labels, self.intensities, self.order, self.groups = (
                torch.cat([a, b]) for a, b in zip(self._fifo_tensors(), batch))
            self._evict()
            return
        n_cls = len(self.classes)
        old_n = torch.bincount(self.labels, minlength=n_cls).tolist()
        new_n = torch.bincount(y, minlength=n_cls).tolist()
        surplus = [max(0, old_n[c] + new_n[c] - self.capacity) for c in range(n_cls)]
        drop_old = [min(surplus[c], old_n[c]) for c in range(n_cls)]
        keep_new = torch.ones(y.shape[0], dtype=torch.bool, device=y.device)
        for c in range(n_cls):
            if surplus[c] > drop_old[c]:  # the batch alone overfills the class: its own first cells go
                keep_new[(y == c).nonzero().flatten()[: surplus[c] - drop_old[c]]] = False
        found = [(self.labels == c).nonzero().flatten()[: drop_old[c]] for c in range(n_cls) if drop_old[c]]
        cut = max([int(f[-1]) + 1 for f in found], default=0)
        keep_head = torch.ones(cut, dtype=torch.bool, device=y.device)
        for f in found:
            keep_head[f] = False
        self.descriptors, self.labels, self.intensities, self.order, self.groups = (
            torch.cat([old[:cut][keep_head], old[cut:], add[keep_new]])
            for old, add in zip(self._fifo_tensors(), batch))

    def _evict(self) -> None:
        keep = torch.ones(len(self), dtype=torch.bool, device=self.labels.device)
        for c in range(len(self.classes)):
            idx = (self.labels == c).nonzero().flatten()
            if idx.numel() > self.capacity:
                oldest_first = idx[torch.argsort(self.order[idx])]
                keep[oldest_first[: idx.numel() - self.capacity]] = False
        if not bool(keep.all()):
            self.descriptors = self.descriptors[keep].contiguous()
            self.labels = self.labels[keep]
            self.intensities = self.intensities[keep]
            self.order = self.order[keep]
            self.groups = self.groups[keep]

    def set_capacity(self, capacity: int) -> "TerrainLibrary":
        """Change the per-class capacity (shrinking keeps the newest)."""
        if capacity < 0:
            raise ValueError(f"capacity: must be >= 0 (0 = unbounded), got {capacity}")
        self.capacity = int(capacity)
        if self.capacity:
            self._evict()
        self.version += 1
        return self

    # -------------------------------------------------------------- save/load
    def save(self, path: str | Path) -> Path:
        """Write the library as a checked checkpoint (atomically: temp file,
        fsync, rename; see :func:`asas_torch.checkpoint_io.save_checked`)."""
        from asas_torch.checkpoint_io import save_checked

        path = Path(path)
        payload = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "classes": list(self.classes),
            # CPU copies: a file written from a library on a GPU loads anywhere.
            "descriptors": self.descriptors.cpu(),
            "labels": self.labels.cpu(),
            "intensities": self.intensities.cpu(),
            "order": self.order.cpu(),
            "descriptor_config": self.descriptor_config,
            "descriptor_state": self.descriptor_state,
            "reference_mean": self.reference_mean,
            "provenance": self.provenance,
            "capacity": self.capacity,
            "preprocess_config": self.preprocess_config,
            "groups": self.groups.cpu(),
        }
        return save_checked(payload, path, what="terrain library")

    @classmethod
    def load(cls, path: str | Path, descriptor_config: Any = None) -> "TerrainLibrary":
        """Read a library saved by :meth:`save`.

        Args:
            path: the ``.pt`` file.
            descriptor_config: if given, the config the caller will describe
                new cells with; a library built with another config is refused.

        Raises:
            LibraryError: the file is missing, not a library, of an unknown
                format version, or built with another descriptor config.
        """
        import warnings

        from asas_torch.checkpoint_io import CheckpointError, UncheckedCheckpointWarning, load_checked

        path = Path(path)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", UncheckedCheckpointWarning)
            try:
                data = load_checked(path, "library")
            except CheckpointError as exc:
                raise LibraryError(str(exc)) from None
        unchecked = any(issubclass(w.category, UncheckedCheckpointWarning) for w in caught)
        if data.get("format") != FORMAT:
            raise LibraryError(f"{path}: not an ASAS terrain library (missing format {FORMAT!r})")
        version = data.get("format_version")
        if version not in READABLE_VERSIONS:
            raise LibraryError(
                f"{path}: library format_version {version!r} is not supported (this version reads "
                f"{', '.join(map(str, READABLE_VERSIONS))})"
            )
        if unchecked:
            if version >= 2:
                raise LibraryError(f"{path}: a format_version {version} library must carry checksums; it is damaged")
            warnings.warn(
                f"{path}: terrain library format_version 1 has no checksum, so damage cannot be detected; "
                f"loaded unchecked. Re-save it to add one: TerrainLibrary.load(p).save(p)",
                UncheckedCheckpointWarning,
                stacklevel=2,
            )
        missing = [k for k in ("classes", "descriptors", "labels", "intensities") if k not in data]
        if missing:
            raise LibraryError(f"{path}: library file lacks {', '.join(missing)}")
        lib = cls(
            data["descriptors"],
            data["labels"],
            data["intensities"],
            data["classes"],
            descriptor_config=migrate_descriptor_config(data.get("descriptor_config"), str(path), version),
            descriptor_state=data.get("descriptor_state") or {},
            reference_mean=data.get("reference_mean"),
            provenance=data.get("provenance") or {},
            capacity=0,
            preprocess_config=data.get("preprocess_config"),
            groups=data.get("groups"),
        )
        if "order" in data:
            lib.order = data["order"].to(torch.int64)
            lib._next = int(lib.order.max()) + 1 if len(lib) else 0
        lib.capacity = int(data.get("capacity") or 0)
        if descriptor_config is not None:
            diffs = config_differences(lib.descriptor_config, _config_dict(descriptor_config))
            if diffs:
                raise LibraryError(
                    f"{path}: library was built with another descriptor config ({'; '.join(diffs)}; "
                    f"library vs requested); rebuild it with `asas library build` or use the library's config"
                )
        return lib
