"""The recordings the web app can show: found under a folder, indexed by (method, task, disturbance, seed)."""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import h5py

from bvcf.data.recording import Recording, RecordingError, find_recordings, load_recording, read_meta



@dataclass(frozen=True)
class Entry:
    path: Path
    method: str
    task: str
    disturbance: str
    seed: int
    success: Optional[bool]


class Catalog:
    """Index of the recordings under ``root``. Files whose header cannot be read are kept in
    ``errors`` (path -> message) instead of stopping the others; loaded recordings are cached."""

    def __init__(self, root: Path, cache_size: int = 8):
        self.root = Path(root)
        self.cache_size = cache_size
        self._cache: OrderedDict[Path, Recording] = OrderedDict()
        self.refresh()

    def refresh(self) -> None:
        self.entries: list[Entry] = []
        self.errors: dict[Path, str] = {}
        for path in find_recordings(self.root):
            try:
                with h5py.File(path, "r") as f:
                    meta = read_meta(f, path)
            except RecordingError as error:
                self.errors[path] = str(error)
                continue
            except (OSError, KeyError, ValueError, TypeError) as error:
                self.errors[path] = f"{path}: not a readable episode recording ({error})"
                continue
            success = meta.get("success")
            self.entries.append(Entry(path, meta["method"], meta["task"], meta["disturbance"], meta["seed"],
                                      success if isinstance(success, bool) else None))

    def values(self, field: str, **fixed) -> list:
        """Sorted distinct values of ``field`` among the entries matching ``fixed``."""
        return sorted({getattr(e, field) for e in self.matching(**fixed)})

    def matching(self, **fixed) -> list[Entry]:
        return [e for e in self.entries if all(getattr(e, k) == v for k, v in fixed.items() if v is not None)]

    def find(self, method: str, task: str, disturbance: str, seed: int) -> Optional[Entry]:
        found = self.matching(method=method, task=task, disturbance=disturbance, seed=seed)
        return found[0] if found else None

    def load(self, entry: Entry) -> Recording:
        """The recording of ``entry``; raises :class:`RecordingError` (and remembers it) when unreadable."""
        if entry.path in self._cache:
            self._cache.move_to_end(entry.path)
            return self._cache[entry.path]
        try:
            recording = load_recording(entry.path)
        except RecordingError as error:
            self.errors[entry.path] = str(error)
            raise
        self._cache[entry.path] = recording
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return recording
