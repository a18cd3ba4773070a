"""Files that survive a crash and files that come from someone else.

Every file the pipeline writes that a later run reads (results, reports,
manifests, checkpoints) is written to a temporary name and renamed into
place, so a kill leaves the old file or the new one, never half of one.
Trial logs are JSON lines appended one at a time; a kill during a write
leaves a torn last line, which is cut off before the next append.

Recordings and demonstrations are exchanged between people, so an HDF5
file is read only when it is self-contained: an external link, a virtual
dataset or external raw storage would make h5py read another file on this
machine (and the web page would show its bytes).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional

import h5py


def temporary_path(path: Path) -> Path:
    """Where ``path`` is written before the rename: beside it, named by the writing process."""
    path = Path(path)
    return path.with_name(f"{path.name}.{os.getpid()}.tmp")


def atomic_write_text(path: Path, text: str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def atomic_write_json(path: Path, data, indent: Optional[int] = 2) -> Path:
    return atomic_write_text(path, json.dumps(data, indent=indent))


def remove_stale_temporaries(folder: Path, pattern: str = "*.tmp") -> list[Path]:
    """Delete the temporary files of writers that died (their process is gone); returns them."""
    removed = []
    for path in Path(folder).glob(pattern) if Path(folder).is_dir() else []:
        pid = path.suffixes[-2][1:] if len(path.suffixes) >= 2 else ""
        if pid.isdigit() and _process_alive(int(pid)):  # a writer still at work (this process included)
            continue
        path.unlink(missing_ok=True)
        removed.append(path)
    return removed


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def read_jsonl(path: Path) -> list[dict]:
    """The complete records of a JSON-lines file; a torn last line (a killed writer) is skipped."""
    records = []
    for line in Path(path).read_text().splitlines() if Path(path).is_file() else []:
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def append_jsonl(path: Path, record: dict) -> None:
    """Append one record and fsync it. A torn tail left by a killed writer is cut off first, so the
    new record never lands on the end of a fragment."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+b") as f:
        f.seek(0, os.SEEK_END)
        size = f.tell()
        if size:
            f.seek(0)
            data = f.read()
            end = data.rfind(b"\n") + 1  # 0 when no line is complete
            if end != size:
                f.truncate(end)
        f.seek(0, os.SEEK_END)
        f.write((json.dumps(record) + "\n").encode())
        f.flush()
        os.fsync(f.fileno())


def hdf5_external_reference(h5: h5py.File) -> Optional[str]:
    """The first object of an open HDF5 file that makes h5py read outside it (an external or soft
    link, a virtual dataset, external raw storage), described; None when the file is self-contained."""
    pending: list[tuple[str, h5py.Group]] = [("/", h5)]
    while pending:
        name, group = pending.pop()
        for key in group.keys():
            child = f"{name.rstrip('/')}/{key}"
            link = group.get(key, getlink=True)
            if isinstance(link, h5py.ExternalLink):
                return f"{child} is an external link to {link.filename}:{link.path}"
            if isinstance(link, h5py.SoftLink):
                return f"{child} is a soft link to {link.path}"
            obj = group.get(key)
            if isinstance(obj, h5py.Group):
                pending.append((child, obj))
            elif isinstance(obj, h5py.Dataset):
                if obj.is_virtual:
                    return f"{child} is a virtual dataset"
                if obj.id.get_create_plist().get_external_count() > 0:
                    return f"{child} keeps its data in an external file"
    return None
