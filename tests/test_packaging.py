"""The package as pip installs it: every subpackage listed, the data files it needs declared."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_of_hexbot_is_installed():
    # pyproject.toml lists the packages by hand (calibration/ is mapped into hexbot.calibration_files):
    # a subpackage missing from the list works from a checkout and is absent from a real install.
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    on_disk = {".".join(init.parent.relative_to(ROOT).parts) for init in (ROOT / "hexbot").rglob("__init__.py")}
    assert on_disk <= set(setuptools["packages"])
    assert (ROOT / setuptools["package-dir"]["hexbot.calibration_files"] / "phantomx.toml").is_file()
