"""Robots and data shipped inside the package (`importlib.resources`), so an installed wheel
runs `jaxcal demo` and `jaxcal paper-example` from any folder."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

ROBOTS = ("puma560", "rx90", "stanford", "iiwa7", "panda_mukca")


def bundled_path(*parts: str) -> Path:
    """A file of the package's bundled data: ``bundled_path("robots", "puma560.toml")``."""
    path = Path(str(resources.files("jaxcal").joinpath(*parts)))
    if not path.exists():
        raise ValueError(f"bundled file {'/'.join(parts)} is missing from the jaxcal package")
    return path


def bundled_robot_path(name: str) -> Path:
    """The robot file of a bundled robot (one of `ROBOTS`)."""
    if name not in ROBOTS:
        raise ValueError(f"no bundled robot {name!r}; bundled robots are {', '.join(ROBOTS)}")
    return bundled_path("robots", f"{name}.toml")
