"""The repository holds code and measured results, never data: no tracked file over 1 MB."""

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIMIT = 1_000_000  # bytes


def test_no_tracked_file_exceeds_one_megabyte():
    listed = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    paths = [ROOT / name for name in listed.decode().split("\0") if name]
    large = [str(p.relative_to(ROOT)) for p in paths if p.is_file() and p.stat().st_size > LIMIT]
    assert not large, f"tracked files over 1 MB (demonstrations, checkpoints, recordings stay untracked): {large}"
