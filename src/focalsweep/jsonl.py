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


def append_record(path: str | Path, record: dict) -> None:
    """Append one record as a line (flushed and fsynced before returning)."""
    line = json.dumps(record, default=json_default, sort_keys=True) + "\n"
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(line)
        fh.flush()
        os.fsync(fh.fileno())


def read_records(path: str | Path) -> tuple[list[dict], int]:
    """(records, torn): every complete line of *path* ([] if it does not exist) and how many lines
    were not complete records (a last line cut off by a crash, or a damaged line)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        return [], 0
    records, torn = [], 0
    lines = text.split("\n")
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            torn += 1
            continue
        if i == len(lines) - 1 or not isinstance(rec, dict):  # no newline after it: the write was cut off
            torn += 1
            continue
        records.append(rec)
    return records, torn
