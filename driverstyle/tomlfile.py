"""Reading the project's TOML files (scenarios, styles, grids) with one-line errors."""

from __future__ import annotations

import tomllib
from pathlib import Path

from driverstyle.types import DriverstyleError


def read_toml(path: str | Path, error: type[DriverstyleError], what: str) -> dict:
    """The parsed file; an unreadable or invalid one raises ``error`` naming ``path``."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except OSError as exc:
        raise error(f"{path}: cannot read {what} ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML ({exc})") from None
