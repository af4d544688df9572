"""The README's Python snippet runs as written on the bundled example and prints what it computes (item 5)."""

import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), flags=re.S)


def test_the_readme_snippet_runs_as_written(tmp_path):
    blocks = python_blocks()
    assert blocks, "the README has no Python snippet"
    for code in blocks:
        # run in a fresh interpreter, from an unrelated folder: nothing but the installed package is needed
        r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        assert r.stderr == ""
        out = r.stdout
        tip = re.search(r"tip \[mm\]: \[\s*(\S+)\s+(\S+)\s+(\S+)\]", out)
        assert tip, out
        x, y, z = map(float, tip.groups())
        # the example: a 90 mm insertion bent towards -y (kappa_c 0.0017 1/mm, theta0 1.3 deg)
        assert 85 < z < 90 and -6 < y < -2 and abs(x) < 1
        assert "converged: True" in out and "AAs used (from 1): [1, 2, 3]" in out
        radius = re.search(r"95 % tip radius \[mm\]: (\S+)", out)
        assert radius and 0 < float(radius.group(1)) < 5, out  # the default method's error bar, a finite mm
