"""Driver styles: IDM prototypes, user styles from TOML, and drivers drawn around a style.

The built-in prototypes are tuned so that the ``car_following`` scenario reproduces the paper's
Table 2 (Style BC, Sec. 4.3); ``driverstyle stats`` on a generated table shows how closely.
"""

from __future__ import annotations

import math
from dataclasses import fields
from pathlib import Path

import numpy as np

from driverstyle.tomlfile import read_toml
from driverstyle.types import Driver, IDMParams, Style, StyleError

#: Built-in styles. Units: accel, decel m/s²; tau s; min_gap m; desired_speed m/s.
BUILTIN_STYLES: dict[str, Style] = {
    # Follows the leader closely and fast: short headway, brisk acceleration, v0 at the limit.
    "aggressive": Style(
        "aggressive",
        IDMParams(accel=2.5, decel=3.0, tau=0.6, min_gap=2.0, desired_speed=32.0, delta=4.0),
        jitter=0.05,
    ),
    # Keeps its distance: long headway, gentle acceleration, v0 just above the start speed.
    "conservative": Style(
        "conservative",
        IDMParams(accel=1.0, decel=2.0, tau=1.5, min_gap=4.0, desired_speed=25.5, delta=4.0),
        jitter=0.05,
    ),
    # Holds the highway's minimum speed (20 m/s) whatever the leader does.
    "keep_speed": Style(
        "keep_speed",
        IDMParams(accel=1.5, decel=3.0, tau=1.5, min_gap=3.0, desired_speed=20.0, delta=4.0),
        jitter=0.03,
    ),
}

_PARAM_NAMES = tuple(f.name for f in fields(IDMParams))


def load_style_file(path: str | Path) -> dict[str, Style]:
    """Styles from a TOML file with ``[styles.<name>]`` tables (the format of docs/ARCHITECTURE.md)."""
    path = Path(path)
    raw = read_toml(path, StyleError, "style file")
    tables = raw.get("styles")
    if not isinstance(tables, dict) or not tables:
        raise StyleError(f"{path}: no [styles.<name>] table found")
    styles: dict[str, Style] = {}
    for name, table in tables.items():
        where = f"{path}: [styles.{name}]"
        if not isinstance(table, dict):
            raise StyleError(f"{where} must be a table")
        unknown = sorted(set(table) - set(_PARAM_NAMES) - {"jitter"})
        if unknown:
            raise StyleError(f"{where}: unknown key {unknown[0]!r}; valid: {', '.join(_PARAM_NAMES)}, jitter")
        values = {}
        for key in _PARAM_NAMES:
            if key not in table:
                if key == "delta":
                    values[key] = 4.0
                    continue
                raise StyleError(f"{where}: missing parameter {key!r}")
            value = table[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise StyleError(f"{where}: {key}={value!r} must be a number")
            if value < 0 or (value == 0 and key != "min_gap"):
                raise StyleError(f"{where}: {key}={value!r} must be positive")
            values[key] = float(value)
        try:
            styles[name] = Style(name, IDMParams(**values), jitter=float(table.get("jitter", 0.05)))
        except StyleError as exc:
            raise StyleError(f"{where}: {exc}") from None
    return styles


def resolve_styles(names: list[str] | None = None, style_file: str | Path | None = None) -> list[Style]:
    """The styles to generate: built-in names, or every style of ``style_file`` (or both)."""
    known = dict(BUILTIN_STYLES)
    if style_file is not None:
        user = load_style_file(style_file)
        known.update(user)
        if names is None:
            return list(user.values())
    if names is None:
        names = list(BUILTIN_STYLES)
    out = []
    for name in names:
        if name not in known:
            raise StyleError(f"unknown style {name!r}; valid: {', '.join(known)}")
        out.append(known[name])
    if not out:
        raise StyleError(f"no style given; valid: {', '.join(known)}")
    return out


def draw_drivers(styles: list[Style], drivers_per_style: int, rng: np.random.Generator) -> list[Driver]:
    """``drivers_per_style`` drivers per style, each with parameters drawn around its prototype.

    Each parameter is the prototype's times exp(jitter·z), z ~ N(0, 1) clipped to ±2: a relative
    spread of ``jitter`` that can never change a parameter's sign.
    """
    if drivers_per_style < 1:
        raise StyleError(f"drivers per style must be ≥ 1, got {drivers_per_style}")
    drivers = []
    for style in styles:
        for i in range(drivers_per_style):
            z = np.clip(rng.standard_normal(len(_PARAM_NAMES)), -2.0, 2.0)
            proto = style.prototype
            values = {
                name: float(getattr(proto, name) * math.exp(style.jitter * zi))
                for name, zi in zip(_PARAM_NAMES, z)
            }
            values["delta"] = proto.delta  # the exponent is the model's shape, not a driver trait
            drivers.append(Driver(f"{style.name}_{i:02d}", style.name, IDMParams(**values)))
    return drivers
