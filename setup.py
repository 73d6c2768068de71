"""Build step that pyproject.toml cannot express: the wheel carries the repository's ``assets/ur5`` and
``configs`` folders as package data under ``mapcal/_data`` (found by ``mapcal/resources.py``), while the
checkout keeps them at the root."""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

DATA = {"assets/ur5": ("*.xml", "*.md"), "configs": ("*.toml",)}  # repository folder -> shipped files


class BuildPyWithData(build_py):
    def run(self):
        super().run()
        root = Path(__file__).resolve().parent
        for folder, patterns in DATA.items():
            target = Path(self.build_lib, "mapcal", "_data", folder)
            shutil.rmtree(target, ignore_errors=True)  # no file a previous build left behind
            target.mkdir(parents=True)
            for pattern in patterns:
                for src in sorted((root / folder).glob(pattern)):
                    shutil.copyfile(src, target / src.name)


setup(cmdclass={"build_py": BuildPyWithData})
