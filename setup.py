"""Only here to ship the top-level dataset_card.md template inside the wheel.

Everything else is configured in pyproject.toml.
"""
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py


class BuildPyWithCard(build_py):
    def run(self):
        super().run()
        card = Path(__file__).parent / "dataset_card.md"
        if card.exists() and not self.editable_mode:
            dst = Path(self.build_lib) / "rubik_dataset" / "data" / "dataset_card.md"
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(card, dst)


setup(cmdclass={"build_py": BuildPyWithCard})
