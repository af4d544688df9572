"""Build hook: ship docs/*.md inside the package, so `needleshape docs TOPIC` works after pip install.

Everything else is in pyproject.toml.
"""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py


class BuildPyWithDocs(build_py):
    def run(self) -> None:
        super().run()
        source = Path(__file__).resolve().parent / "docs"
        target = Path(self.build_lib) / "needleshape" / "docs"
        target.mkdir(parents=True, exist_ok=True)
        for page in sorted(source.glob("*.md")):
            shutil.copyfile(page, target / page.name)


setup(cmdclass={"build_py": BuildPyWithDocs})
