"""The README's Python and curl snippets and examples/lab_script.py, run as written against
a live server (only the URL is replaced)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys

import pytest

from conftest import REPO

DEFAULT_URL = "http://127.0.0.1:8640"


def readme_block(section: str, language: str) -> str:
    text = (REPO / "README.md").read_text()
    start = text.index(section)
    found = re.search(rf"```{language}\n(.*?)```", text[start:], re.S)
    assert found, f"no {language} block after {section!r}"
    return found.group(1)


def test_the_readme_python_snippet(server, tmp_path):
    code = readme_block("### From Python", "python")
    assert DEFAULT_URL in code and '"out/giesekus"' in code
    # The snippet names examples/ relative to the repository root: it runs from there, with
    # its output directory moved into tmp_path.
    code = code.replace(DEFAULT_URL, server.url)
    code = code.replace('"out/giesekus"', repr(str(tmp_path / "out")))
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    last = result.stdout.replace("\r", "\n").strip().splitlines()[-1]
    assert last.startswith("succeeded {'t': 20.0"), last
    shear = float(re.search(r"'wall_shear_stress': ([0-9.e-]+)", last).group(1))
    assert shear == pytest.approx(0.763012, abs=1e-5)  # docs/verification.md §7.5, De = 1
    assert (tmp_path / "out" / "provenance.json").is_file()


@pytest.mark.skipif(shutil.which("curl") is None, reason="no curl")
def test_the_readme_curl_snippet(server):
    script = readme_block("### With curl", "sh").replace(DEFAULT_URL, server.url)
    result = subprocess.run(["bash", "-euo", "pipefail", "-c", script], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert re.fullmatch(r"/v1/runs/\d+", lines[0]), lines[0]
    assert "event: end" in result.stdout
    assert '"state":"succeeded"' in result.stdout
    assert lines[-1].startswith("0.5,32,"), lines[-1]  # the last row of series.csv


def test_the_lab_script(server, tmp_path):
    result = subprocess.run(
        [sys.executable, str(REPO / "examples" / "lab_script.py"), "--server", server.url,
         "--de", "1", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stderr
    row = result.stdout.strip().splitlines()[-1].split()
    # De, run, state, wall stress, steady, N1, steady, path
    assert row[0] == "1" and row[2] == "succeeded", row
    assert row[3] == row[4] == "0.7630" and row[5] == row[6] == "1.1187", row
    assert (tmp_path / "de-1" / "series.csv").is_file()
