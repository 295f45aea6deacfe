"""Append-only JSON-lines files: the capture store's frame list and the batch run log.

One record per line, appended, flushed and fsynced, so a run of 10 000 records costs one short
write each (rewriting a whole JSON file after every record grew from 11 to 21 ms per frame
between frame 100 and 1500). A process killed mid-append leaves at most one torn last line:
:func:`read_records` skips it and says so; every earlier record is intact.
"""

from __future__ import annotations

import json
import os
from pathlib import Path


def json_default(o):
    """numpy scalars and arrays as Python values; anything else as its string."""
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def json_safe(v):
    """*v* as strict JSON holds it: non-finite floats as null (a bare NaN is not JSON: strict
    readers refuse the file), numpy values and anything else as :func:`json_default` gives them."""
    import math

    if isinstance(v, dict):
        return {str(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    if not isinstance(v, (str, int, float, bool, type(None))):
        v = json_default(v)  # numpy scalars and arrays as Python values, anything else as its text
        if isinstance(v, list):
            return json_safe(v)
    return None if isinstance(v, float) and not math.isfinite(v) else v


def append_record(path: str | Path, record: dict) -> None:
    """Append one record as a line (flushed and fsynced before returning). A torn last line (a
    crash mid-append) is first moved to ``NAME.torn`` and cut off, so the new record starts a line
    of its own and never merges with the fragment."""
    line = (json.dumps(record, default=json_default, sort_keys=True) + "\n").encode("utf-8")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)  # a log in a folder not made yet (--log new/run.jsonl)
    with open(path, "ab+") as fh:
        end = fh.seek(0, os.SEEK_END)
        if end:
            fh.seek(end - 1)
            if fh.read(1) != b"\n":
                _cut_torn_line(fh, path, end)
        fh.seek(0, os.SEEK_END)
        fh.write(line)
        fh.flush()
        os.fsync(fh.fileno())


def _cut_torn_line(fh, path: Path, end: int) -> None:
    """Move the bytes after the last newline of an open file to NAME.torn and truncate them."""
    start = max(0, end - (1 << 20))
    while True:  # find the last newline, reading back in blocks
        fh.seek(start)
        i = fh.read(end - start).rfind(b"\n")
        if i >= 0 or start == 0:
            cut = start + i + 1 if i >= 0 else 0
            break
        start = max(0, start - (1 << 20))
    fh.seek(cut)
    fragment = fh.read(end - cut)
    with open(path.with_name(path.name + ".torn"), "ab") as keep:
        keep.write(fragment + b"\n")
        keep.flush()
        os.fsync(keep.fileno())
    fh.truncate(cut)


def check_run_log(path: str | Path, keys: tuple[str, ...], what: str = "run log") -> None:
    """Refuse to append to a file that is not a run log: an existing, non-empty ``path`` must hold
    JSON objects with ``keys``, one per line (a torn last line aside). Nothing is written."""
    from .errors import ConfigError

    path = Path(path)
    if not path.exists():
        return
    if not path.is_file():
        raise ConfigError(f"the {what} {path} is not a file; pass --log FILE (nothing was written).")
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    lines = head.split(b"\n")
    if len(head) == 1 << 16:
        lines = lines[:-1]  # the block may end inside a line
    for n, raw in enumerate(lines[:-1] if not head.endswith(b"\n") else lines, start=1):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError):
            rec = None
        if rec is None and n > 1:  # a run log with a damaged line inside (not its last): say which, and how to go on
            raise ConfigError(f"line {n} of the {what} {path} is damaged (not JSON): remove that line, or move the log "
                              "aside (or pass --log another file), then run again (nothing was written).")
        if not isinstance(rec, dict) or not all(k in rec for k in keys):
            raise ConfigError(f"{path} is not a {what} (line {n} is not a record with {', '.join(keys)}): "
                              "--log appends to a run log only; pass a new file or a run log (nothing was written).")


def read_records(path: str | Path) -> tuple[list[dict], int]:
    """(records, torn): every complete line of *path* ([] if it does not exist) and how many lines
    were not complete records (a last line cut off by a crash, or a damaged line)."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        return [], 0
    records, torn = [], 0
    lines = data.split(b"\n")
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line.decode("utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError):
            torn += 1
            continue
        if i == len(lines) - 1 or not isinstance(rec, dict):  # no newline after it: the write was cut off
            torn += 1
            continue
        records.append(rec)
    return records, torn
