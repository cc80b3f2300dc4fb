"""Persistence of the trafficability model: a checksummed text file plus an
append-only sample journal (thesis 4.3.2; SPEC.md section 2).

The model file is human-readable, one line per queue as in the thesis
(``q <terrain> <bin> <metric> <values oldest first>``), with a version header
and a SHA-256 checksum line at the end. It is written atomically: a temporary
file in the same folder, fsync, rename over the old file, fsync of the
folder. Every operation accepted after a save (samples, HSD decisions, new
terrains, queue-size changes) is appended to ``<file>.journal`` with its
sequence number and a CRC-32 before it changes the model; loading replays the
journal entries newer than the file's ``seq``. So a crash at any moment, also
in the middle of a save, loses nothing that was accepted. A damaged file is
refused with :class:`ModelFileError` naming it; it is never replaced by an
empty model.
"""

from __future__ import annotations

import hashlib
import os
import zlib
from pathlib import Path

import numpy as np
import torch

from asas_torch.traffic.queues import METRICS, N_BINS

__all__ = ["ModelFileError", "MAGIC", "VERSION", "model_to_text", "model_from_text", "save_model", "load_model", "Journal"]

MAGIC = "ASAS-TRAFFIC-MODEL"
VERSION = 1
JOURNAL_MAGIC = "ASAS-TRAFFIC-JOURNAL"


class ModelFileError(ValueError):
    """A model or journal file is damaged, truncated or of another version."""


def _journal_path(path: Path) -> Path:
    return path.with_name(path.name + ".journal")


# ---------------------------------------------------------------- text form
def model_to_text(model) -> str:
    """The file text of ``model`` (checksum line included)."""
    lines = [
        f"{MAGIC} {VERSION}",
        "# ASAS-torch trafficability model: one line per queue, oldest sample first;",
        "# slip as a fraction, sinkage and roughness in mm; do not edit (checksummed).",
        f"queue_size {model.queue_size}",
        f"high_slip_detection {int(model.high_slip_detection)}",
    ]
    for key in sorted(model.options):
        lines.append(f"option {key} {model.options[key]!r}")
    lines.append("terrains " + " ".join(model.terrains))
    lines.append(f"seq {model.seq_}")
    for reason in sorted(model.skipped_):
        lines.append(f"skipped {reason.replace(' ', '_')} {model.skipped_[reason]}")
    q = model._queues
    # All active windows in one gather, oldest first: slot of age a sits at
    # position n - 1 - a of its line.
    values, ages, count = q.arrays()
    order = np.argsort(-ages, axis=-1, kind="stable")  # oldest (largest age) first
    ordered = np.take_along_axis(values, order[:, :, None, :], axis=-1).tolist()
    skip = (q.capacity - count).tolist()
    for t, name in enumerate(model.terrains):
        for b in range(N_BINS):
            k = skip[t][b]
            for m, metric in enumerate(METRICS):
                vals = " ".join(map(repr, ordered[t][b][m][k:]))
                lines.append(f"q {name} {b} {metric} {vals}".rstrip())
    for t, name in enumerate(model.terrains):
        st = model._hsd[t]
        if st.active or st.detections:
            lines.append(
                f"hsd {name} {int(st.active)} {st.slope_bin if st.slope_bin is not None else -1} "
                f"{st.m} {st.p_value!r} {st.detections}"
            )
            for b, s, k, r in st.arrivals:
                lines.append(f"hsd_sample {name} {b} {s!r} {k!r} {r!r}")
    lines.append("end")
    body = "\n".join(lines) + "\n"
    digest = hashlib.sha256(body.encode()).hexdigest()
    return body + f"sha256 {digest}\n"


def _literal(text: str, where: str):
    import ast

    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        raise ModelFileError(f"{where}: cannot read value {text!r}") from None


def model_from_text(text: str, source: str):
    """Parse and verify a model file's text (``source`` names it in errors)."""
    from asas_torch.traffic.hsd import HSDState
    from asas_torch.traffic.model import TrafficabilityModel

    if not text.startswith(MAGIC + " "):
        raise ModelFileError(f"{source}: not a trafficability model file (no '{MAGIC}' header)")
    first = text.split("\n", 1)[0]
    try:
        version = int(first.split()[1])
    except (IndexError, ValueError):
        raise ModelFileError(f"{source}: bad header line {first!r}") from None
    if version != VERSION:
        raise ModelFileError(f"{source}: file version {version} is not supported (expected {VERSION})")
    cut = text.rfind("\nsha256 ")
    if cut < 0 or not text.endswith("\n"):
        raise ModelFileError(f"{source}: truncated or damaged (no checksum line at the end)")
    body, check = text[: cut + 1], text[cut + 1 :].split()
    if len(check) != 2 or hashlib.sha256(body.encode()).hexdigest() != check[1]:
        raise ModelFileError(f"{source}: checksum mismatch: the file is damaged; refusing to load it")
    header: dict[str, str] = {}
    options: dict = {}
    skipped: dict[str, int] = {}
    queues: dict[tuple[str, int], dict[str, list[float]]] = {}
    hsd: dict[str, dict] = {}
    for lineno, line in enumerate(body.split("\n")[1:], start=2):
        if not line or line.startswith("#") or line == "end":
            continue
        where = f"{source}:{lineno}"
        key, _, rest = line.partition(" ")
        if key == "q":
            parts = rest.split(" ")
            if len(parts) < 3 or parts[2] not in METRICS:
                raise ModelFileError(f"{where}: bad queue line")
            try:
                vals = [float(v) for v in parts[3:]]
                queues.setdefault((parts[0], int(parts[1])), {})[parts[2]] = vals
            except ValueError:
                raise ModelFileError(f"{where}: bad number in queue line") from None
        elif key == "option":
            name, _, value = rest.partition(" ")
            options[name] = _literal(value, where)
        elif key == "skipped":
            reason, _, count = rest.partition(" ")
            skipped[reason.replace("_", " ")] = int(count)
        elif key == "hsd":
            p = rest.split(" ")
            hsd.setdefault(p[0], {"samples": []}).update(
                active=bool(int(p[1])), slope_bin=int(p[2]), m=int(p[3]), p_value=_literal(p[4], where), detections=int(p[5])
            )
        elif key == "hsd_sample":
            p = rest.split(" ")
            hsd.setdefault(p[0], {"samples": []})["samples"].append((int(p[1]), float(p[2]), float(p[3]), float(p[4])))
        elif key in ("queue_size", "high_slip_detection", "terrains", "seq"):
            header[key] = rest
        else:
            raise ModelFileError(f"{where}: unknown line type {key!r}")
    for need in ("queue_size", "high_slip_detection", "terrains", "seq"):
        if need not in header:
            raise ModelFileError(f"{source}: missing '{need}' line")
    try:
        model = TrafficabilityModel(
            header["terrains"].split(),
            int(header["queue_size"]),
            bool(int(header["high_slip_detection"])),
            **options,
        )
    except (TypeError, ValueError) as exc:
        raise ModelFileError(f"{source}: {exc}") from None
    for (name, b), metrics in queues.items():
        if name not in model.terrains or not 0 <= b < N_BINS or set(metrics) != set(METRICS):
            raise ModelFileError(f"{source}: queue {name} {b} is incomplete or unknown")
        lengths = {len(v) for v in metrics.values()}
        if len(lengths) != 1 or lengths.pop() > model.queue_size:
            raise ModelFileError(f"{source}: queue {name} {b}: metric lines of different lengths or over N")
        t = model.terrains.index(name)
        model._queues.load_window(t, b, torch.tensor([metrics[m] for m in METRICS], dtype=torch.float64))
    for name, info in hsd.items():
        if name not in model.terrains:
            raise ModelFileError(f"{source}: HSD state for unknown terrain {name!r}")
        t = model.terrains.index(name)
        st = HSDState(
            active=info.get("active", False),
            slope_bin=None if info.get("slope_bin", -1) < 0 else info["slope_bin"],
            m=info.get("m", 0),
            p_value=info.get("p_value"),
            arrivals=list(info["samples"]),
            detections=info.get("detections", 0),
        )
        model._hsd[t] = st
        for b, s, k, r in st.arrivals:
            model._push(model._hsd_queues, t, b, (s, k, r))
    model.seq_ = int(header["seq"])
    model.skipped_.update(skipped)
    model._recompute(range(len(model.terrains)))
    return model


# ---------------------------------------------------------------- journal
def _crc(text: str) -> str:
    return f"{zlib.crc32(text.encode()) & 0xFFFFFFFF:08x}"


def _encode_op(seq: int, op: tuple) -> str:
    kind, *args = op
    text = " ".join([str(seq), kind] + [repr(a) if isinstance(a, float) else str(a) for a in args])
    return f"{text} {_crc(text)}\n"


class Journal:
    """Append-only journal of accepted operations (one line each)."""

    def __init__(self, path: Path, fsync: bool):
        self.path = Path(path)
        self.fsync = fsync
        self._fh = open(self.path, "ab")

    def append(self, ops: list[tuple], model) -> None:
        seq = model.seq_
        data = "".join(_encode_op(seq + i + 1, op) for i, op in enumerate(ops)).encode()
        self._fh.write(data)
        self._fh.flush()
        if self.fsync:
            os.fsync(self._fh.fileno())
        model.seq_ = seq + len(ops)

    def close(self) -> None:
        self._fh.close()


def read_journal(path: Path) -> tuple[list[tuple[int, str, list[str]]], int]:
    """Entries of a journal and the byte length of its complete lines.

    A last line without its newline (a write cut off by a crash) is ignored;
    a complete line with a bad CRC is an error.
    """
    if not path.exists():
        return [], 0
    raw = path.read_bytes()
    good = raw.rfind(b"\n") + 1
    entries = []
    for lineno, line in enumerate(raw[:good].decode(errors="replace").split("\n")[:-1], start=1):
        text, _, crc = line.rpartition(" ")
        if not text or _crc(text) != crc:
            raise ModelFileError(f"{path}:{lineno}: journal line is damaged (CRC mismatch); refusing to load")
        seq, kind, *args = text.split(" ")
        entries.append((int(seq), kind, args))
    return entries, good


def _replay(model, entries, source: Path) -> None:
    for seq, kind, args in entries:
        if seq <= model.seq_:
            continue  # already in the model file (saved after it was journaled)
        if seq != model.seq_ + 1:
            raise ModelFileError(f"{source}: journal entry {seq} does not follow the model's {model.seq_}")
        if kind == "add":
            model.add(args[0], float(args[1]), float(args[2]), float(args[3]), float(args[4]))
        elif kind == "accept_hsd":
            model.accept_hsd(args[0])
        elif kind == "discard_hsd":
            model.discard_hsd(args[0])
        elif kind == "add_terrain":
            model.add_terrain(args[0])
        elif kind == "set_queue_size":
            model.set_queue_size(int(args[0]))
        else:
            raise ModelFileError(f"{source}: unknown journal operation {kind!r}")
        model.seq_ = seq


# ---------------------------------------------------------------- save/load
def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def save_model(model, path, bind: bool = True) -> Path:
    """Write ``model`` atomically to ``path`` and (``bind``) journal every
    later update next to it; ``bind=False`` writes a snapshot only."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = model_to_text(model).encode()
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)
    if not bind:
        return path
    # The file now holds every operation up to seq_; the journal restarts.
    # A crash before this truncation is harmless: the entries' seq numbers
    # are not above the file's, so loading skips them.
    jpath = _journal_path(path)
    if model._journal is not None:
        model._journal.close()
    with open(jpath, "wb") as fh:
        fh.flush()
        os.fsync(fh.fileno())
    model._journal = Journal(jpath, bool(model.options.get("journal_fsync", True)))
    return path


def load_model(path, bind: bool = True):
    """Load ``path``, replay its journal, and (``bind``) keep journaling there."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: trafficability model file not found")
    try:
        text = path.read_bytes().decode()
    except UnicodeDecodeError:
        raise ModelFileError(f"{path}: not a text file (damaged?); refusing to load it") from None
    model = model_from_text(text, str(path))
    jpath = _journal_path(path)
    entries, good = read_journal(jpath)
    _replay(model, entries, jpath)
    if bind:
        if jpath.exists() and jpath.stat().st_size != good:
            with open(jpath, "r+b") as fh:  # drop a cut-off last line before appending
                fh.truncate(good)
        model._journal = Journal(jpath, bool(model.options.get("journal_fsync", True)))
    return model
