"""The README's examples run: every fenced block whose info string is `bash readme-test`.

    ```bash readme-test
    lpwm data make balls --out /tmp/x --episodes 4 --frames 8 --overwrite
    ```

Each block runs as one `bash -euo pipefail` script (so a failing line fails the block) with a
timeout of $LPWM_README_TIMEOUT seconds (default 120), in a fresh temporary folder that stands
for the repository root: the repository's top-level files and folders are linked into it, so a
path such as `tests/golden/dlp` means what it means from the repository root, while what a block
creates lands in the temporary folder. $LPWM_REPO names the repository itself. The virtual
environment's `bin` comes first on PATH (`lpwm`, `python`).
Without README.md, or without such blocks, the test is skipped.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
INFO = "bash readme-test"
FENCE = re.compile(r"^(?P<indent>[ ]{0,3})(?P<fence>`{3,}|~{3,})[ \t]*(?P<info>[^\n`]*)$")


def readme_blocks(text: str, info: str = INFO) -> list[tuple[int, str]]:
    """(first line number, code) of each fenced block whose info string is exactly `info`
    (CommonMark fences: ``` or ~~~, three or more, closed by the same kind at least as long)."""
    blocks, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        fence, start, body = m.group("fence"), i + 1, []
        i += 1
        while i < len(lines):
            close = FENCE.match(lines[i])
            if close and close.group("fence")[0] == fence[0] and len(close.group("fence")) >= len(fence) \
                    and not close.group("info").strip():
                break
            body.append(lines[i])
            i += 1
        if " ".join(m.group("info").split()) == info:
            blocks.append((start + 1, "\n".join(body) + "\n"))
        i += 1
    return blocks


def _blocks() -> list:
    if not README.is_file():
        return [pytest.param(None, marks=pytest.mark.skip(reason="no README.md"), id="no-readme")]
    found = readme_blocks(README.read_text(encoding="utf-8"))
    if not found:
        return [pytest.param(None, marks=pytest.mark.skip(reason=f"README.md has no `{INFO}` blocks"),
                             id="no-blocks")]
    return [pytest.param(b, id=f"README.md:{b[0]}") for b in found]


NOT_LINKED = {".git", ".venv", "runs", "out", "data_local"}  # version control and run outputs


def _workdir(tmp_path: Path) -> Path:
    """tmp/work, with the repository's top-level entries linked into it (so that X resolves)."""
    work = tmp_path / "work"
    work.mkdir()
    for entry in REPO.iterdir():
        if entry.name not in NOT_LINKED:
            (work / entry.name).symlink_to(entry, target_is_directory=entry.is_dir())
    return work


@pytest.mark.parametrize("block", _blocks())
def test_readme_block(block, tmp_path):
    line, code = block
    env = dict(os.environ, LPWM_REPO=str(REPO), OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"),
               PATH=str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", ""))
    timeout = float(os.environ.get("LPWM_README_TIMEOUT", "120"))
    try:
        proc = subprocess.run(["bash", "-euo", "pipefail", "-c", code], cwd=_workdir(tmp_path), env=env,
                              capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"README.md block at line {line} ran over {timeout:g} s "
                    f"($LPWM_README_TIMEOUT):\n{code}\n--- output so far ---\n{(e.stdout or b'')[-2000:]!r}")
    assert proc.returncode == 0, (f"README.md block at line {line} exited {proc.returncode}:\n{code}\n"
                                  f"--- stdout ---\n{proc.stdout[-3000:]}\n--- stderr ---\n{proc.stderr[-3000:]}")


def test_block_extraction():
    text = ("intro\n```bash readme-test\nlpwm --help\necho 'a ``` b'\n```\n"
            "```bash\nnot this\n```\n~~~~ bash   readme-test\nx\n~~~\n```\n~~~~\n"
            "```python readme-test\nno\n```\n")
    assert readme_blocks(text) == [(3, "lpwm --help\necho 'a ``` b'\n"), (10, "x\n~~~\n```\n")]
    assert readme_blocks("no fences at all") == []
