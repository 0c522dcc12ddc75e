"""The shared input beside the record: ``X.tlog.shared.jsonl`` (``docs/zenoh.md``, "Recording and
replaying shared input").

A sharing station (``[zenoh] share_tracks``) takes reports that never came on a MAVLink link:
the other stations' tracks and plans, drained by :class:`adapters.runner.Pipeline` before a due
cycle.  ``--record X.tlog`` records them in ``X.tlog.shared.jsonl`` (:class:`SharedWriter`), and
``gcs replay X.tlog`` ingests them again (:class:`SharedReader`), each batch just before the cycle
it was ingested before live, so that the replay reproduces the live events.

The format, one JSON object a line (UTF-8):

* a header, ``{"gcs_shared": 1}`` (the format's version), first in every file;
* one line per batch of reports taken in one drain::

    {"cycle_s": 1700000012.0, "packets": 4711, "reports": [{"type": "PositionReport",
     "track_id": "sys:1@B", "time_s": 1700000011.5, ...}, {"type": "IntentReport", ...}]}

  ``cycle_s``: the scheduler's next cycle when the batch was drained (the cycle it was ingested
  before); ``packets``: how many packets the
  pipeline had taken by then (``Pipeline.taken``: it orders a batch among packets stamped at
  exactly ``cycle_s``); ``reports``: each report's class name as ``type`` and every field of it
  (enums by value, tuples as lists; floats as Python's ``json`` writes them, ``repr``, so they
  read back exactly).

A line that is not that (bad JSON, a truncated last line, a field missing or of the wrong type,
an unknown type) is counted as ``shared_bad_line``, with a message naming the file, the line and
the problem, and skipped.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from adapters.recording import TlogWriter
from gcs import model
from gcs.counters import Counters
from gcs.errors import GcsError
from gcs.model import Report

SUFFIX = ".shared.jsonl"
VERSION = 1
BAD_LINE = "shared_bad_line"
MAX_LINE_BYTES = 64 << 20  # a longer line is bad (not read into memory whole)

_TYPES: dict[str, type[Any]] = {cls.__name__: cls for cls in typing.get_args(model.Report)}


def sidecar_path(record: str | Path) -> Path:
    """Where the shared input of the record ``X.tlog`` is: ``X.tlog.shared.jsonl``."""
    record = Path(record)
    return record.with_name(record.name + SUFFIX)


@dataclass(frozen=True, slots=True)
class SharedBatch:
    """The reports of one drain, ingested before the cycle at ``cycle_s`` once the pipeline has
    taken ``packets`` packets; ``where`` names the file and line it was read from (for messages)."""

    cycle_s: float
    packets: int
    reports: tuple[Report, ...]
    where: str = ""


# -- reports to and from JSON ------------------------------------------------------------------

def report_to_dict(report: Report) -> dict[str, Any]:
    """``{"type": <class name>, <field>: <value>, ...}``: enums by value, tuples as lists."""
    out: dict[str, Any] = {"type": type(report).__name__}
    for f in dataclasses.fields(report):
        v = getattr(report, f.name)
        out[f.name] = v.value if isinstance(v, enum.Enum) else list(v) if isinstance(v, tuple) else v
    return out


def _decode(hint: Any, v: Any, name: str) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if v is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _decode(inner, v, name)
    if origin is tuple:
        if not isinstance(v, list):
            raise ValueError(f"{name!r} is {type(v).__name__}, not a list")
        (inner, _) = typing.get_args(hint)
        return tuple(_decode(inner, x, name) for x in v)
    if hint is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{name!r} is {type(v).__name__}, not a number")
        return float(v)
    if hint is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"{name!r} is {type(v).__name__}, not an integer")
        return v
    if hint is bool or hint is str:
        if not isinstance(v, hint):
            raise ValueError(f"{name!r} is {type(v).__name__}, not {hint.__name__}")
        return v
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            return hint(v)
        except (ValueError, TypeError):
            raise ValueError(f"{name!r} = {str(v)[:40]!r} is not a {hint.__name__}") from None
    raise ValueError(f"{name!r}: no reader for {hint}")  # pragma: no cover - every Report field is covered


_HINTS: dict[str, dict[str, Any]] = {}


def _hints(cls: type[Any]) -> dict[str, Any]:
    """A report class's fields and their types, in order."""
    out = _HINTS.get(cls.__name__)
    if out is None:
        hints = typing.get_type_hints(cls)
        out = _HINTS[cls.__name__] = {f.name: hints[f.name] for f in dataclasses.fields(cls)}
    return out


def report_from_dict(obj: Any) -> Report:
    """The report :func:`report_to_dict` wrote; ``ValueError`` naming the problem otherwise."""
    if not isinstance(obj, dict):
        raise ValueError(f"a report is {type(obj).__name__}, not an object")
    name = obj.get("type")
    cls = _TYPES.get(name) if isinstance(name, str) else None
    if cls is None:
        raise ValueError(f"report type {str(name)[:40]!r} (one of {', '.join(_TYPES)})")
    hints = _hints(cls)
    if len(obj) != len(hints) + 1 or not all(f in obj for f in hints):
        extra = sorted(set(obj) - set(hints) - {"type"})
        if extra:
            raise ValueError(f"{name}: unknown field {extra[0][:40]!r}")
        raise ValueError(f"{name}: no {next(f for f in hints if f not in obj)!r}")
    kwargs = {f: _decode(hint, obj[f], f) for f, hint in hints.items()}
    report: Report = cls(**kwargs)
    return report


def batch_line(batch: SharedBatch) -> bytes:
    d = {"cycle_s": batch.cycle_s, "packets": batch.packets, "reports": [report_to_dict(r) for r in batch.reports]}
    return (json.dumps(d, separators=(",", ":")) + "\n").encode()


def parse_line(text: str | bytes, where: str = "") -> SharedBatch | None:
    """One line: a batch, or None for a header; ``ValueError`` naming the problem otherwise."""
    try:
        obj = json.loads(text)
    except RecursionError:
        raise ValueError("not JSON (nested too deep)") from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise ValueError(f"not JSON ({str(exc)[:120]})") from None
    if not isinstance(obj, dict):
        raise ValueError(f"not a JSON object but {type(obj).__name__}")
    if "gcs_shared" in obj:
        if obj["gcs_shared"] != VERSION or len(obj) != 1:
            raise ValueError(f"header {str(obj)[:80]} (this gcs reads {{\"gcs_shared\": {VERSION}}})")
        return None
    if set(obj) != {"cycle_s", "packets", "reports"}:
        raise ValueError(f"fields {sorted(obj)[:6]} (cycle_s, packets, reports expected)")
    cycle_s = _decode(float, obj["cycle_s"], "cycle_s")
    packets = _decode(int, obj["packets"], "packets")
    if packets < 0:
        raise ValueError(f"'packets' = {packets}")
    reports = obj["reports"]
    if not isinstance(reports, list) or not reports:
        raise ValueError("'reports' is not a list of reports")
    return SharedBatch(cycle_s, packets, tuple(report_from_dict(r) for r in reports), where)


# -- the writer --------------------------------------------------------------------------------

class SharedWriter(TlogWriter):
    """Writes the sidecar: the header, then one line per :meth:`write_batch` (a
    :class:`~adapters.runner.Pipeline` ``shared_record``).  The same flush policy and log rotation
    as the tlog (:class:`~adapters.recording.TlogWriter`: :meth:`tick`, :meth:`reopen`; a new file
    starts with the header).  A write that fails (disk full) is counted as ``record_write_error``,
    never raised.  Only the run loop's thread calls it."""

    def __init__(self, path: str | Path, counters: Counters, **kwargs: Any) -> None:
        super().__init__(path, **kwargs)
        self.counters = counters
        self.batches = 0  # batch lines written, over every file

    def start(self) -> SharedWriter:
        if self._fh is None:
            super().start()
            self._header()
        return self

    def __enter__(self) -> SharedWriter:
        return self.start()

    def _header(self) -> None:
        if self._fh is not None and self._fh.tell() == 0:
            self.write_raw(json.dumps({"gcs_shared": VERSION}).encode() + b"\n")

    def reopen(self) -> bool:
        opened = super().reopen()
        if opened:
            self._header()
        return opened

    def tick(self) -> None:
        try:
            super().tick()
        except (OSError, ValueError) as exc:  # a flush that fails (disk full): counted, the run goes on
            self.counters.problem("record_write_error", f"shared input {self.path}: cannot write: {exc}")

    def write_batch(self, batch: SharedBatch) -> None:
        try:
            self.write_raw(batch_line(batch))
            self.batches += 1
        except (OSError, ValueError, RuntimeError) as exc:
            self.counters.problem("record_write_error", f"shared input {self.path}: cannot write: {exc}")


# -- the reader --------------------------------------------------------------------------------

class SharedReader:
    """Reads a sidecar back, one batch at a time (:meth:`next_batch`, a
    :class:`~adapters.runner.Pipeline` ``shared_input``), in the file's order.  Bad lines are
    counted (``shared_bad_line``) and skipped.  A context manager: the file is open from
    :meth:`start` to :meth:`stop`."""

    def __init__(self, path: str | Path, counters: Counters) -> None:
        self.path = Path(path)
        self.counters = counters
        self._fh: IO[bytes] | None = None
        self.line = 0  # lines read so far
        self.batches = 0  # batches handed on
        self.bad = 0

    def start(self) -> SharedReader:
        if self._fh is None:
            try:
                self._fh = open(self.path, "rb")  # noqa: SIM115 - closed in stop()
            except OSError as exc:
                raise GcsError(f"opening the shared input {self.path}", str(exc.strerror or exc)) from None
        return self

    def stop(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> SharedReader:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def next_batch(self) -> SharedBatch | None:
        """The next valid batch, or None at the end of the file."""
        fh = self._fh
        if fh is None:
            return None
        while True:
            raw = fh.readline(MAX_LINE_BYTES + 1)
            if not raw:
                return None
            self.line += 1
            where = f"{self.path} line {self.line}"
            if len(raw) > MAX_LINE_BYTES:
                while raw and not raw.endswith(b"\n"):  # skip the rest of it
                    raw = fh.readline(MAX_LINE_BYTES)
                self._bad(where, f"longer than {MAX_LINE_BYTES} bytes")
                continue
            if not raw.strip():
                self._bad(where, "empty")
                continue
            try:
                batch = parse_line(raw, where)
            except (ValueError, TypeError) as exc:
                cut = "" if raw.endswith(b"\n") else " (the last line, with no end of line: the record was cut short)"
                self._bad(where, f"{exc}{cut}")
                continue
            if batch is not None:
                self.batches += 1
                return batch

    def _bad(self, where: str, problem: str) -> None:
        self.bad += 1
        self.counters.problem(BAD_LINE, f"shared input {where}: {problem}: skipped")


def read_batches(path: str | Path, counters: Counters) -> list[SharedBatch]:
    """Every valid batch of a sidecar (tests, tools)."""
    out = []
    with SharedReader(path, counters) as reader:
        while (b := reader.next_batch()) is not None:
            out.append(b)
    return out


__all__ = ["BAD_LINE", "SUFFIX", "VERSION", "SharedBatch", "SharedReader", "SharedWriter", "batch_line",
           "parse_line", "read_batches", "report_from_dict", "report_to_dict", "sidecar_path"]
