"""Shared fixtures: the real data in ../shared/data (beside the repository)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


def shared_data_dir() -> Path | None:
    env = os.environ.get("NEEDLESHAPE_SHARED")
    candidates = [Path(env) / "data"] if env else []
    candidates.append(Path(__file__).resolve().parents[2] / "shared" / "data")
    for c in candidates:
        if c.is_dir():
            return c
    return None


@pytest.fixture(scope="session")
def shared_data() -> Path:
    d = shared_data_dir()
    if d is None:
        pytest.skip("../shared/data (the real needle and jig files) is not beside the repository")
    return d


@pytest.fixture(scope="session")
def jig_dir(shared_data: Path) -> Path:
    return shared_data / "jig-calibration" / "3CH-4AA-0002_2021-03-20"


@pytest.fixture(scope="session")
def needle_0004(shared_data: Path):
    from needleshape.needle import Needle

    return Needle.from_file(shared_data / "needles" / "needle_params_3CH-4AA-0004.json")


@pytest.fixture(autouse=True, scope="session")
def _no_compile_notice():
    """Keep the CLI's first-run compile notice out of other tests' stderr.

    ``needleshape.cli.main`` announces numba's compilation once per process (``needleshape.warmup``),
    which would land in whichever test first compiles a kernel; tests/test_warmup.py installs its own.
    """
    import types

    from needleshape import warmup

    warmup._announcer = types.SimpleNamespace(prog="")  # as if already announced: main() registers nothing
    yield
