"""A trafficability model's file: save, load, open, the journal of every
accepted operation, and the replay of a journal (thesis 4.3.2; the format is
in :mod:`asas_torch.traffic.persistence`).

:class:`FileBinding` is the part of
:class:`~asas_torch.traffic.model.TrafficabilityModel` that deals with its
file. Persistence reads and writes only the model's state
(``export_state`` / ``from_state``) and holds the file's lock and journal
(:class:`~asas_torch.traffic.persistence.ModelFile`); the model applies the
journal's committed operations through its own public methods.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from asas_torch.traffic import persistence as P
from asas_torch.traffic.checks import TrafficInputError
from asas_torch.traffic.journal import JournalBatch
from asas_torch.traffic.state import ModelState

__all__ = ["FileBinding"]


class FileBinding:
    """Save / load / open / close for a model class with ``export_state``,
    ``from_state``, the journaled operations (``add``, ``add_many``,
    ``accept_hsd``, ``discard_hsd``, ``add_terrain``, ``set_queue_size``) and
    the counters ``seq_``, ``skipped_``, ``ingested_``. The bound file is
    ``self._file`` (None while unbound)."""

    _file: P.ModelFile | None

    def _journal_write(self, ops: list[tuple], source: Any = None, batch: bool = False,
                       skipped: dict | None = None) -> None:
        if self._file is not None and self._file.journal is not None:
            self.seq_ = self._file.append(ops, self.seq_, source=source, batch=batch, skipped=skipped)
        else:
            self.seq_ += len(ops) + (2 if batch or source is not None else 0)

    def _apply(self, op: tuple) -> None:
        kind, *args = op
        getattr(self, kind)(*args)  # the journaled ops are public methods of the same name

    def _replay(self, batches: list[JournalBatch], source: Path) -> None:
        """Apply a journal's committed operations (see :func:`~asas_torch.traffic.journal.committed`)."""
        for item in batches:
            try:
                if item.framed and item.ops and all(op[0] == "add" for op in item.ops):
                    cols = list(zip(*(op[1:] for op in item.ops)))  # one vectorised add, as it was accepted
                    self.add_many(list(cols[0]), *(np.array(c, dtype=np.float64) for c in cols[1:5]))
                else:
                    for op in item.ops:
                        self._apply(op)
            except (TrafficInputError, ValueError, IndexError) as exc:
                what = "batch ending at entry" if item.framed else "entry"
                raise P.ModelFileError(f"{source}: journal {what} {item.seq} cannot be applied ({exc})") from None
            self.skipped_.update(item.skipped)
            if item.record is not None:
                self.ingested_.append(item.record)
            self.seq_ = item.seq

    @classmethod
    def _build(cls, state: ModelState, batches: list[JournalBatch], source: Path) -> "FileBinding":
        model = cls.from_state(state)
        model._replay(batches, source)
        return model

    def save(self, path: str | Path, bind: bool = True, lock_timeout: float | None = None) -> Path:
        """Write the model atomically to ``path`` (text, checksummed). With
        ``bind`` (default) later updates go to the journal ``path +
        '.journal'`` before they change the model, so nothing accepted is lost
        between saves; ``bind=False`` writes a snapshot and leaves any
        current binding alone. Binding takes the file's writer lock
        (``<path>.lock``, held until :meth:`close`; a second writer waits
        ``lock_timeout`` seconds, then gets
        :class:`~asas_torch.traffic.persistence.ModelLockedError`)."""
        self._file = P.save_state(self.export_state(), path, self._file, bind=bind, lock_timeout=lock_timeout)
        return Path(path)

    @classmethod
    def load(cls, path: str | Path, bind: bool = True, lock_timeout: float | None = None) -> "FileBinding":
        """Load ``path`` and replay its journal's committed entries; refuse a
        damaged file, a missing journal the file expects, or a journal that is
        not a file with a :class:`~asas_torch.traffic.persistence.ModelFileError`.
        ``bind`` takes the writer lock (see :meth:`save`)."""
        model, binding = P.load_file(path, cls._build, bind=bind, lock_timeout=lock_timeout)
        model._file = binding
        return model

    @classmethod
    def open(cls, path: str | Path, lock_timeout: float | None = None, **kwargs: Any) -> "FileBinding":
        """Load ``path`` if it exists, else create a model with ``kwargs``,
        save it there at once and bind it (so every sample is journaled).
        The writer lock is taken first, so two processes never both create."""
        p = Path(path)
        lock = P.lock_model(p, lock_timeout)
        try:
            if p.exists():
                model, binding = P.load_file(p, cls._build, bind=True, lock=lock)
                model._file = binding
                return model
            P.check_no_orphan_journal(p)
            model = cls(**kwargs)
            model._file = P.ModelFile(p, lock)
            model.save(p)
            return model
        except BaseException:
            lock.release()
            raise

    def close(self) -> None:
        """Close the journal and release the writer lock (the model stays
        usable, unbound)."""
        if self._file is not None:
            self._file.close()
            self._file = None

