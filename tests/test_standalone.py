"""The repository alone is enough: a copy of it in a folder with nothing beside it runs its golden
parity tests (none skipped), and no tracked file points outside the repository for fixtures."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# not part of the repository's content: version control, environments, caches, run outputs
IGNORED = shutil.ignore_patterns(".git", ".venv", "__pycache__", ".pytest_cache", "*.egg-info",
                                 "runs", "out", "data_local")
# a few golden tests that read every kind of fixture file, and the shipped paper configs
SELECTED = [
    "tests/test_golden_model.py::test_reference_case[lpwm_action]",
    "tests/test_golden_world.py::test_context_golden[lpwm_goal]",
    "tests/test_golden_world.py::test_policy_rollout_steps[lpwm_multiview]",
    "tests/test_fast_mode.py::test_fast_losses_match_reference[dlp]",
    "tests/test_convert.py::test_pth_checkpoint_round_trip[dlp]",
    "tests/test_presets.py::test_every_reference_config_is_a_preset",
]


@pytest.mark.slow
def test_copy_without_siblings_runs_the_golden_tests(tmp_path):
    copy = tmp_path / "alone" / "lpwm"
    shutil.copytree(REPO, copy, ignore=IGNORED, symlinks=True)
    assert sorted(p.name for p in copy.parent.iterdir()) == ["lpwm"]
    env = {k: v for k, v in os.environ.items() if k not in ("LPWM_REFERENCE_DIR", "PYTHONPATH")}
    env.update(PYTHONPATH=str(copy / "src"), OMP_NUM_THREADS=env.get("OMP_NUM_THREADS", "1"))

    where = subprocess.run(
        [sys.executable, "-c", "import lpwm; from lpwm.reference.fixtures import default_reference_dir;"
                               "print(lpwm.__file__); print(default_reference_dir())"],
        cwd=copy, env=env, capture_output=True, text=True, check=True).stdout.split("\n")
    assert Path(where[0]).resolve().is_relative_to(copy / "src")
    assert Path(where[1]).resolve() == copy / "tests" / "golden"

    report = tmp_path / "junit.xml"
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rs",
                           f"--junitxml={report}", *SELECTED],
                          cwd=copy, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    suite = ET.parse(report).getroot()
    suite = suite if suite.tag == "testsuite" else suite.find("testsuite")
    counts = {k: int(suite.get(k)) for k in ("tests", "skipped", "failures", "errors")}
    assert counts == {"tests": len(SELECTED), "skipped": 0, "failures": 0, "errors": 0}, proc.stdout


def test_no_tracked_file_reads_fixtures_from_outside():
    """Fixture paths stay inside the repository (tests/golden), in code and in the docs."""
    outside = ("../" + "shared", "shared/" + "reference", "reference-" + "spec")
    files = [p for top in ("src", "tests", "docs", "benchmarks", "scripts") for p in (REPO / top).rglob("*")
             if p.suffix in (".py", ".md", ".sh", ".toml", ".json", ".txt") and p.is_file()]
    files += [REPO / "README.md", REPO / "Makefile", REPO / "pyproject.toml"]
    hits = [f"{p.relative_to(REPO)}:{i}: {line.strip()}" for p in files
            for i, line in enumerate(p.read_text(encoding="utf-8", errors="replace").splitlines(), 1)
            if any(s in line for s in outside)]
    assert not hits, "\n".join(hits)
