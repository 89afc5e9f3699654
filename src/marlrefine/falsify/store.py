"""Append-only JSON-lines store of evaluations, one file per spec.

Every batch is appended, flushed and fsynced before the falsifier hears of
it. On load, a torn last line or an incomplete trailing batch (a crash while
writing) is cut off, so a resumed campaign re-evaluates exactly that batch
and the final file equals that of an uninterrupted run. A sidecar
``<spec>.meta.json`` records the options the store was made with; resuming
with different ones is refused.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


class StoreError(ValueError):
    """The store on disk does not belong to this campaign."""


class EvaluationStore:
    def __init__(self, path: str | os.PathLike, identity: dict[str, Any]):
        self.path = Path(path)
        self.meta_path = self.path.with_suffix(".meta.json")
        self.identity = identity

    def load(self) -> list[dict]:
        """The complete batches on disk (the file is truncated to them)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.meta_path.exists():
            stored = json.loads(self.meta_path.read_text())
            diff = sorted(k for k in set(stored) | set(self.identity) if stored.get(k) != self.identity.get(k))
            if diff:
                k = diff[0]
                raise StoreError(f"'{self.path}' was made with {k} = {stored.get(k)!r}, not {self.identity.get(k)!r}; "
                                 f"rerun with the same options to resume, or use a new --out")
        else:
            tmp = self.meta_path.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.identity, indent=2, sort_keys=True) + "\n")
            os.replace(tmp, self.meta_path)
        if not self.path.exists():
            return []
        raw = self.path.read_bytes()
        records, good_bytes, offset = [], 0, 0
        for line in raw.splitlines(keepends=True):
            offset += len(line)
            if not line.endswith(b"\n"):
                break  # torn write
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                break
            good_bytes = offset
        # keep whole batches only
        keep = len(records)
        if records:
            last = records[-1]["batch"]
            in_last = sum(1 for r in records if r["batch"] == last)
            if in_last < records[-1]["batch_size"]:
                keep -= in_last
        if keep < len(records) or good_bytes < len(raw):
            lines = raw.splitlines(keepends=True)[:keep]
            with open(self.path, "wb") as fh:
                fh.write(b"".join(lines))
                fh.flush()
                os.fsync(fh.fileno())
        return records[:keep]

    def append(self, records: list[dict]) -> None:
        data = "".join(json.dumps(r) + "\n" for r in records).encode()
        with open(self.path, "ab") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
