"""The README is a landing page: short, with the two commands, and its task example runs as printed."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MAX_LINES = 250
HEADING = re.compile(r"^#{1,6}\s")


def example_under(heading_words: str) -> str:
    """The first ```python block under the heading that contains ``heading_words``, before the next heading."""
    lines = README.read_text().splitlines()
    starts = [i for i, line in enumerate(lines) if HEADING.match(line) and heading_words in line]
    assert starts, f"README.md has no heading containing {heading_words!r}"
    block, inside = [], False
    for line in lines[starts[0] + 1:]:
        if inside:
            if line.strip() == "```":
                return "\n".join(block) + "\n"
            block.append(line)
        elif line.strip() == "```python":
            inside = True
        elif HEADING.match(line):
            break
    raise AssertionError(f"no complete ```python block under the README heading containing {heading_words!r}")


def test_the_reuse_example_runs_in_a_fresh_interpreter():
    """A fresh interpreter, as a user's script would be: the example's own imports must register the ids."""
    code = example_under("Reuse the tasks")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-3000:]


def test_the_readme_is_short_and_gives_the_two_commands():
    text = README.read_text()
    count = len(text.splitlines())
    assert count <= MAX_LINES, f"README.md has {count} lines; at most {MAX_LINES} (the rest belongs in docs/)"
    for command in ("make run", "make test"):
        assert command in text, f"README.md does not mention `{command}`"
