"""``needleshape docs [TOPIC]``: the documentation that ships with the package.

The wheel carries ``docs/*.md`` as package data (``needleshape/docs/``, copied by ``setup.py`` at
build time), so a pip-installed user reads the same text as the repository. From a source
checkout (editable install, ``PYTHONPATH=src``) the repository's ``docs/`` is read instead.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import InputFileError


def docs_dir() -> Path | None:
    """Folder of the documentation: the package's copy, else the source checkout's ``docs/``."""
    from importlib import resources

    packaged = Path(str(resources.files("needleshape") / "docs"))
    if packaged.is_dir() and any(packaged.glob("*.md")):
        return packaged
    checkout = Path(__file__).resolve().parents[3] / "docs"
    return checkout if checkout.is_dir() else None


def topics() -> dict[str, Path]:
    """Topic name -> markdown file."""
    d = docs_dir()
    return {} if d is None else {p.stem: p for p in sorted(d.glob("*.md"))}


def _title(path: Path) -> str:
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("#"):
            return line.lstrip("# ").strip()
    return ""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("docs", help="print the documentation (installed with the package)",
                       description="Print a documentation topic as markdown; without TOPIC, list the topics.")
    p.add_argument("topic", nargs="?", metavar="TOPIC", help="e.g. conventions, tissue, live (default: list them)")
    p.add_argument("--path", action="store_true", help="print the file's path instead of its text (default: the text)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    found = topics()
    if not found:
        raise InputFileError("no documentation found in this installation")
    if args.topic is None:
        width = max(len(t) for t in found) + 2
        print("topics (needleshape docs TOPIC):")
        for name, path in found.items():
            print(f"  {name.ljust(width)}{_title(path)}")
        return 0
    topic = args.topic.removesuffix(".md")
    if topic not in found:
        raise InputFileError(f"no documentation topic {args.topic!r} (topics: {', '.join(found)})")
    if args.path:
        print(found[topic])
    else:
        sys.stdout.write(found[topic].read_text(encoding="utf-8"))
    return 0
