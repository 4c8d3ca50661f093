"""Real and simulated trajectories into the trajectory table: NGSIM files and SUMO FCD output.

Both importers return an :class:`ImportResult`: the validated table (DESIGN.md columns, SI units)
and a report of what was dropped or split and why. Writing is the caller's job
(:func:`driverstyle.table.write_table`, atomic).

In both, ``accel[t] = (speed[t+dt] − speed[t]) / dt`` from the next row of the same vehicle, so
the contract ``speed[t+dt] = max(0, speed[t] + accel[t]·dt)`` holds on every row of an episode
but the last; a row whose next step is missing from the file has no action and is dropped.
"""

from __future__ import annotations

import gzip
import math
import re
import xml.etree.ElementTree as ET
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from driverstyle.table import validate_table
from driverstyle.types import GAP_RANGE, DriverstyleError, ImportFormatError

FOOT = 0.3048  # m
NGSIM_DT = 0.1  # s; NGSIM frames are 10 Hz
DEFAULT_LENGTH = 5.0  # m, SUMO's default passenger-car length

#: The columns of the original US DOT trajectory files, in file order (their .txt has no header).
NGSIM_COLUMNS = (
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X",
    "Global_Y", "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "Preceding",
    "Following", "Space_Headway", "Time_Headway",
)
#: Internal field -> NGSIM column (CamelCase; the metric extracts use the same names lower-cased).
_NGSIM_FIELDS = {
    "vehicle": "Vehicle_ID", "frame": "Frame_ID", "local_y": "Local_Y", "length": "v_Length",
    "speed": "v_Vel", "lane": "Lane_ID", "leader": "Preceding",
}
#: Leader columns already joined in metric extracts (e.g. the shared I-80 file).
_JOINED_FIELDS = {"leader_y": "preceding_local_y", "leader_length": "preceding_length", "leader_speed": "preceding_vel"}
_LENGTH_FIELDS = ("local_y", "length", "speed", "leader_y", "leader_length", "leader_speed")  # ft -> m
# Lower-case names that mark a metric file. ``v_length`` is left out: the data.transportation.gov
# CSV (feet) spells that one column in lower case among its CamelCase ones.
_METRIC_MARKERS = frozenset({c.lower() for c in NGSIM_COLUMNS} - {"v_length"} | set(_JOINED_FIELDS.values()))
# (field, "<" or ">", limit, unit, what the values look like instead): medians outside are mixed units.
_PLAUSIBLE = {
    "feet": (("speed", "<", 3.0, "ft/s", "m/s"), ("length", "<", 8.0, "ft", "metres")),
    "metric": (
        ("speed", ">", 45.0, "m/s", "ft/s"), ("leader_speed", ">", 45.0, "m/s", "ft/s"),
        ("length", ">", 12.0, "m", "feet"), ("leader_length", ">", 12.0, "m", "feet"),
    ),
}
# File-name words that say nothing about which recording a file is (dropped from the qualifier).
_GENERIC_WORDS = frozenset({"ngsim", "pairs", "pair", "trajectories", "trajectory", "data", "tidy", "df", "vehicles"})


@dataclass(frozen=True)
class ImportResult:
    """An imported trajectory table and what the import dropped or split, and why.

    ``report`` keys: ``file``, ``format``, ``dt`` (s), ``rows_read``, ``dropped_rows`` (reason ->
    rows), ``episode_splits`` (reason -> count), ``rows``, ``episodes``, ``drivers``, ``notes``,
    plus importer-specific figures.
    """

    table: pd.DataFrame
    report: dict

    def summary(self) -> str:
        """One paragraph for a person: what came in, what was kept, what was dropped and why."""
        r = self.report

        def listing(counts: dict) -> str:
            return ", ".join(f"{n:,} {k.replace('_', ' ')}" for k, n in counts.items() if n) or "none"

        text = (
            f"{r['file']} ({r['format']}, dt {r['dt']:g} s): {r['rows_read']:,} rows read; kept "
            f"{r['rows']:,} rows in {r['episodes']:,} episodes of {r['drivers']:,} drivers. "
            f"Dropped rows: {listing(r['dropped_rows'])}. Episode splits: {listing(r['episode_splits'])}."
        )
        return " ".join([text, *r.get("notes", [])])


# --------------------------------------------------------------------------------------------
# Shared steps
# --------------------------------------------------------------------------------------------


def _check_positive(name: str, value: float, *, allow_zero: bool = False) -> float:
    ok = isinstance(value, (int, float)) and math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise DriverstyleError(f"{name} must be a {'non-negative' if allow_zero else 'positive'} number, got {value!r}")
    return float(value)


def _starts(values: np.ndarray) -> np.ndarray:
    """True where a sorted array's value differs from the previous row's (and on row 0)."""
    return np.r_[True, values[1:] != values[:-1]]


def _accel(owner: np.ndarray, step: np.ndarray, speed: np.ndarray, dt: float) -> np.ndarray:
    """(speed one step later − speed) / dt (m/s²) for rows sorted by owner (vehicle or
    episode) and step number; NaN where the file has no next step for the same owner."""
    has_next = np.r_[(owner[1:] == owner[:-1]) & (np.diff(step) == 1), False]
    return (np.where(has_next, np.r_[speed[1:], np.nan], np.nan) - speed) / dt


def _since_first(values: np.ndarray, segment: np.ndarray) -> np.ndarray:
    """``values`` minus the first value of their segment (each segment's rows contiguous)."""
    starts = np.flatnonzero(_starts(segment))
    return values - np.repeat(values[starts], np.diff(np.r_[starts, len(values)]))


def _episode_ids(base: pd.Series, segment: np.ndarray) -> pd.Series:
    """``<base>/epNNN``: the segments numbered from 0 within each base, in row order."""
    number = pd.Series(_starts(segment).astype(int)).groupby(base.to_numpy()).cumsum() - 1
    return base.reset_index(drop=True) + "/ep" + number.map("{:03d}".format)


def _finish(out: pd.DataFrame, report: dict, path: Path) -> ImportResult:
    if len(out) == 0:
        dropped = ", ".join(f"{n} {k}" for k, n in report["dropped_rows"].items() if n)
        raise ImportFormatError(f"{path}: no rows left to import ({dropped or 'the file has none'})")
    table = validate_table(out, str(path))
    report.update(rows=len(table), episodes=int(table["episode_id"].nunique()), drivers=int(table["driver_id"].nunique()))
    return ImportResult(table, report)


def _stem(path: Path) -> str:
    name = path.name
    for suffix in (".gz", ".xml", ".csv", ".txt", ".parquet", ".pq"):
        if name.lower().endswith(suffix):
            name = name[: -len(suffix)]
    return name or path.name


# --------------------------------------------------------------------------------------------
# NGSIM
# --------------------------------------------------------------------------------------------


def ngsim_qualifier(path: str | Path) -> str:
    """The driver-id qualifier of an NGSIM file: its name's specific words joined by '-'
    (``ngsim_i80_0400_0415_pairs.parquet`` → ``i80-0400-0415``, ``trajectories-0400-0415.txt`` →
    ``0400-0415``), so that vehicle ids of different files never collide."""
    words = [w for w in re.split(r"[^0-9a-z]+", _stem(Path(path)).lower()) if w and w not in _GENERIC_WORDS]
    return "-".join(words) or _stem(Path(path))


def _read_delimited(path: Path, sep: str) -> pd.DataFrame:
    # The US DOT .txt files have no header: a numeric first field means data, named by NGSIM_COLUMNS.
    first = pd.read_csv(path, sep=sep, header=None, nrows=1, dtype=str)
    if not pd.isna(pd.to_numeric(first.iloc[0, 0], errors="coerce")):
        if first.shape[1] != len(NGSIM_COLUMNS):
            raise ImportFormatError(
                f"{path}: a header-less NGSIM file must have the {len(NGSIM_COLUMNS)} standard columns "
                f"({', '.join(NGSIM_COLUMNS)}), found {first.shape[1]}"
            )
        return pd.read_csv(path, sep=sep, header=None, names=list(NGSIM_COLUMNS))
    return pd.read_csv(path, sep=sep)


def _read_ngsim_file(path: Path) -> pd.DataFrame:
    name = path.name.lower().removesuffix(".gz")
    try:
        if name.endswith((".parquet", ".pq")):
            return pd.read_parquet(path)
        if name.endswith(".txt"):
            return _read_delimited(path, r"\s+")
        if name.endswith(".csv"):
            return _read_delimited(path, ",")
    except ImportFormatError:
        raise
    except Exception as exc:  # noqa: BLE001 - any parse failure is the file's fault
        message = str(exc).splitlines()[0] if str(exc) else ""
        raise ImportFormatError(f"{path}: not a readable NGSIM file ({type(exc).__name__}: {message})") from None
    raise ImportFormatError(f"{path}: an NGSIM file must end in .csv, .txt, .parquet or .pq (optionally .gz)")


def _ngsim_columns(raw: pd.DataFrame, path: Path) -> tuple[str, dict[str, str]]:
    """The file's unit system ("feet" or "metric") and its column for each internal field."""
    columns = [str(c) for c in raw.columns]
    camel = [c for c in columns if c in NGSIM_COLUMNS]
    metric = [c for c in columns if c in _METRIC_MARKERS]
    if camel and metric:
        raise ImportFormatError(
            f"{path}: mixed units: NGSIM's CamelCase feet columns ({', '.join(camel[:4])}) beside metric "
            f"lower-case ones ({', '.join(metric[:4])}); use one unit system per file"
        )
    if camel:
        by_lower = {c.lower(): c for c in columns}  # v_length may be lower case (see _METRIC_MARKERS)
        wanted = {f: by_lower.get(c.lower(), c) for f, c in _NGSIM_FIELDS.items()}
        unit = "feet"
    elif metric:
        wanted = {f: c.lower() for f, c in _NGSIM_FIELDS.items()}
        joined = {f: c for f, c in _JOINED_FIELDS.items() if c in columns}
        if joined and len(joined) < len(_JOINED_FIELDS):
            missing = [c for c in _JOINED_FIELDS.values() if c not in columns]
            raise ImportFormatError(
                f"{path}: missing column(s) {', '.join(missing)} of the joined leader columns "
                f"{', '.join(_JOINED_FIELDS.values())}"
            )
        wanted.update(joined)
        unit = "metric"
    else:
        raise ImportFormatError(
            f"{path}: not an NGSIM trajectory file: none of its columns ({', '.join(columns[:6])}) "
            f"is an NGSIM column ({', '.join(_NGSIM_FIELDS.values())}, or lower-cased in metres)"
        )
    missing = [c for c in wanted.values() if c not in columns]
    if missing:
        raise ImportFormatError(f"{path}: missing column(s) {', '.join(missing)} (NGSIM, {unit})")
    return unit, wanted


def _ids(values: pd.Series) -> pd.Series:
    """Vehicle ids as strings, ``1234`` whether the file holds 1234, 1234.0 or '1234'."""
    text = values.astype(str).str.strip()
    number = pd.to_numeric(text, errors="coerce")
    whole = number.notna() & (number % 1 == 0)
    return text.where(~whole, number.where(whole, 0).astype("int64").astype(str)).where(values.notna(), "")


def _ngsim_fields(raw: pd.DataFrame, unit: str, names: dict[str, str], path: Path) -> pd.DataFrame:
    """The internal fields in SI units, checked for plausible magnitudes."""
    df = pd.DataFrame({"vehicle": _ids(raw[names["vehicle"]]), "leader": _ids(raw[names["leader"]])})
    df.loc[df["leader"].isin(["0", ""]), "leader"] = ""  # Preceding 0: no leader
    for f in ("frame", "lane", *[f for f in _LENGTH_FIELDS if f in names]):
        values = pd.to_numeric(raw[names[f]], errors="coerce")
        bad = values.isna() & raw[names[f]].notna()
        if bad.any():
            raise ImportFormatError(f"{path}: column {names[f]} is not numeric at row {int(np.flatnonzero(bad)[0])}")
        df[f] = values.to_numpy(dtype=float)
    for f, side, limit, unit_name, instead in _PLAUSIBLE[unit]:
        if f in df and df[f].notna().any():
            median = float(df[f].median())
            if median < limit if side == "<" else median > limit:
                raise ImportFormatError(
                    f"{path}: mixed units: column {names[f]} has median {median:.3g}, implausible in "
                    f"{unit_name} (it looks like {instead})"
                )
    if df["frame"].isna().any() or (df["frame"] % 1 != 0).any():
        raise ImportFormatError(f"{path}: column {names['frame']} must hold whole frame numbers")
    df["frame"] = df["frame"].astype("int64")
    if unit == "feet":
        for f in _LENGTH_FIELDS:
            if f in df:
                df[f] *= FOOT
    return df


def _join_leaders(df: pd.DataFrame) -> pd.DataFrame:
    """The leader's local_y, length and speed at the same frame, through ``Preceding``."""
    leaders = df[["frame", "vehicle", "local_y", "length", "speed"]].rename(
        columns={"vehicle": "leader", "local_y": "leader_y", "length": "leader_length", "speed": "leader_speed"}
    )
    return df.merge(leaders, on=["frame", "leader"], how="left", validate="many_to_one")


def _drop_unusable(df: pd.DataFrame) -> tuple[pd.DataFrame, dict[str, int]]:
    """The car-following rows, and how many others were dropped per reason (each row under its
    first reason, in this order)."""
    reasons = {
        "no_leader": df["leader"].eq("").to_numpy(),
        "leader_not_in_frame": df["leader_y"].isna().to_numpy(),
        "nan_or_negative_speed": ~(df["speed"].ge(0) & df["leader_speed"].ge(0)).to_numpy(),
        "no_lane": ~(df["lane"] % 1 == 0).to_numpy(),  # NaN or not a whole lane number
        "gap_not_positive": ~df["gap"].gt(0).to_numpy(),
        "leader_beyond_200m": df["gap"].gt(GAP_RANGE).to_numpy(),
        "no_next_frame": df["accel"].isna().to_numpy(),  # last frame, or next speed missing
    }
    dropped: dict[str, int] = {}
    drop = np.zeros(len(df), dtype=bool)
    for reason, mask in reasons.items():
        dropped[reason] = int((mask & ~drop).sum())
        drop |= mask
    kept = df[~drop].reset_index(drop=True)
    kept["lane"] = kept["lane"].astype("int64")
    return kept, dropped


def _pair_segments(kept: pd.DataFrame) -> tuple[np.ndarray, dict[str, int]]:
    """Episode number of each kept row (sorted by vehicle, frame): a new one at a new vehicle,
    leader or lane, or a jump in frames; and the count of splits per reason."""
    same = ~_starts(kept["vehicle"].to_numpy())
    leader_change = same & _starts(kept["leader"].to_numpy())
    lane_change = same & ~leader_change & _starts(kept["lane"].to_numpy())
    frame_step = np.r_[0, np.diff(kept["frame"].to_numpy())]
    jump = same & ~leader_change & ~lane_change & (frame_step != 1)
    # More frames than recorded rows between two kept rows: frames missing from the file itself.
    missing_frames = jump & (frame_step > np.r_[0, np.diff(kept["raw_index"].to_numpy())])
    splits = {
        "leader_change": int(leader_change.sum()),
        "lane_change": int(lane_change.sum()),
        "frames_missing_in_file": int(missing_frames.sum()),
        "rows_dropped_between": int((jump & ~missing_frames).sum()),
    }
    return np.cumsum(~same | leader_change | lane_change | jump), splits


def import_ngsim(path: str | Path, *, min_duration: float = 5.0, period: str | None = None) -> ImportResult:
    """Import an NGSIM trajectory file as car-following episodes.

    Reads the original US DOT files (CamelCase columns in feet and ft/s; ``.csv`` with a header,
    or whitespace-separated ``.txt`` with or without one) and lower-cased metric extracts
    (metres and m/s; ``.parquet``/``.csv``), with the leader's ``preceding_local_y``,
    ``preceding_length`` and ``preceding_vel`` joined or, without them, found through
    ``preceding`` at the same frame.

    One episode per continuous leader–follower pair: a change of leader or lane, a gap in the
    frames or a dropped row starts a new one; episodes shorter than ``min_duration`` s
    (rows × 0.1 s) are dropped. ``driver_id`` is ``<qualifier>:<vehicle id>``, the qualifier being
    ``period`` or :func:`ngsim_qualifier` of the file name. ``t`` (s) counts frames from the
    episode's first; ``position`` (m) is ``local_y`` minus its first value; ``speed`` is NGSIM's
    speed in m/s (``v_Acc`` is not used: the action is the speed difference, see the module);
    ``gap`` = leader ``local_y`` − leader length − ``local_y`` (bumper to bumper; NGSIM's
    ``Space_Headway`` is front to front and, in the reconstructed data, inconsistent with the
    positions). Rows without a leader, with the leader absent from the frame, with a NaN or
    negative speed, a gap ≤ 0 or beyond 200 m are dropped and counted in the report.

    ``lane`` is NGSIM's ``Lane_ID − 1``. NGSIM numbers lanes from the median (lane 1 is the
    leftmost), so 0 here is the LEFTMOST lane, unlike DESIGN.md's 0 = rightmost: the lanes are
    kept as recorded; mirroring them would need each section's lane count, which the file does
    not carry. Extra columns: ``frame_id`` (NGSIM frame) and ``leader_id``.
    """
    path = Path(path)
    min_duration = _check_positive("min_duration", min_duration, allow_zero=True)
    if period is not None and not str(period).strip():
        raise DriverstyleError("period must be a non-empty name, e.g. 'i80-0400-0415'")
    if not path.is_file():
        raise ImportFormatError(f"{path}: no such file")
    raw = _read_ngsim_file(path)
    unit, names = _ngsim_columns(raw, path)
    df = _ngsim_fields(raw, unit, names, path)
    rows_read = len(df)

    duplicated = df.duplicated()
    df = df[~duplicated]
    clash = df.duplicated(["vehicle", "frame"])
    if clash.any():
        row = df[clash].iloc[0]
        raise ImportFormatError(
            f"{path}: vehicle {row['vehicle']} appears twice at frame {row['frame']} with different values; "
            "a file merging several locations or periods? import one at a time"
        )
    df = df.sort_values(["vehicle", "frame"], kind="stable").reset_index(drop=True)
    if "leader_y" not in df:
        df = _join_leaders(df)
    # A row's index within its vehicle's recorded rows tells missing frames from dropped rows.
    df["raw_index"] = df.groupby("vehicle", sort=False).cumcount().to_numpy()
    df["accel"] = _accel(df["vehicle"].to_numpy(), df["frame"].to_numpy(), df["speed"].to_numpy(), NGSIM_DT)
    df["gap"] = df["leader_y"] - df["leader_length"] - df["local_y"]

    kept, dropped = _drop_unusable(df)
    dropped_rows = {"duplicate": int(duplicated.sum()), **dropped}
    segment, splits = _pair_segments(kept)

    size = np.bincount(segment)[segment]  # rows of each row's episode
    short = size * NGSIM_DT < min_duration - 1e-9
    dropped_rows["short_episode"] = int(short.sum())
    short_episodes = int(len(np.unique(segment[short])))
    kept, segment = kept[~short].reset_index(drop=True), segment[~short]

    qualifier = str(period).strip() if period is not None else ngsim_qualifier(path)
    driver = qualifier + ":" + kept["vehicle"]
    out = pd.DataFrame({
        "driver_id": driver,
        "episode_id": _episode_ids(driver, segment),
        "t": np.round(_since_first(kept["frame"].to_numpy(), segment) * NGSIM_DT, 9),
        "position": _since_first(kept["local_y"].to_numpy(), segment),
        "lane": kept["lane"].to_numpy() - 1,
        "speed": kept["speed"].to_numpy(),
        "accel": kept["accel"].to_numpy(),
        "gap": kept["gap"].to_numpy(),
        "leader_speed": kept["leader_speed"].to_numpy(),
        "source": "ngsim",
        "frame_id": kept["frame"].to_numpy(),
        "leader_id": qualifier + ":" + kept["leader"],
    })
    report = {
        "file": str(path), "format": f"ngsim-{unit}", "qualifier": qualifier, "dt": NGSIM_DT,
        "min_duration": min_duration, "rows_read": rows_read, "dropped_rows": dropped_rows,
        "episode_splits": splits, "short_episodes": short_episodes,
        "notes": [
            f"{short_episodes} episode(s) shorter than {min_duration:g} s dropped.",
            "lane = NGSIM Lane_ID - 1 (0 = NGSIM lane 1, the leftmost; not mirrored).",
        ],
    }
    return _finish(out, report, path)


# --------------------------------------------------------------------------------------------
# SUMO FCD
# --------------------------------------------------------------------------------------------

_FCD_ATTRIBUTES = ("id", "type", "speed", "pos", "lane", "odometer", "leaderID", "leaderGap", "leaderSpeed")


def _open_binary(path: Path):
    """The file, decompressed when it is gzip (by its magic bytes, whatever its name)."""
    with open(path, "rb") as f:
        magic = f.read(2)
    return gzip.open(path, "rb") if magic == b"\x1f\x8b" else open(path, "rb")


def _iter_elements(path: Path, roots: tuple[str, ...], what: str):
    """Stream an XML file whose root must be one of ``roots``: first ``("root", root)``, then
    iterparse's ``(event, element)`` pairs; the caller clears elements. Any XML or gzip failure
    becomes one :class:`ImportFormatError` line."""
    try:
        with _open_binary(path) as f:
            events = ET.iterparse(f, events=("start", "end"))
            _, root = next(events)
            if root.tag not in roots:
                raise ImportFormatError(f"{path}: not {what}: root element <{root.tag}>, expected <{'> or <'.join(roots)}>")
            yield "root", root
            yield from events
    except ET.ParseError as exc:
        raise ImportFormatError(f"{path}: not {what} (not well-formed XML: {exc})") from None
    except (OSError, EOFError, zlib.error) as exc:
        raise ImportFormatError(f"{path}: not {what} (unreadable: {exc})") from None


def _parse_fcd(path: Path) -> tuple[pd.DataFrame, np.ndarray]:
    """One row per ``<vehicle>`` element (attributes as strings, None when absent) with the index
    of its timestep, and the timesteps' times (s)."""
    times: list[float] = []
    step: list[int] = []
    columns: dict[str, list] = {a: [] for a in _FCD_ATTRIBUTES}
    elements = _iter_elements(path, ("fcd-export",), "a SUMO FCD file (sumo --fcd-output)")
    _, root = next(elements)
    for event, elem in elements:
        if event == "start":
            if elem.tag == "timestep":
                try:
                    times.append(float(elem.get("time", "")))
                except ValueError:
                    raise ImportFormatError(f"{path}: <timestep> without a numeric time") from None
        elif elem.tag == "vehicle":
            step.append(len(times) - 1)
            get = elem.attrib.get
            for name, values in columns.items():
                values.append(get(name))
        elif elem.tag == "timestep":
            root.clear()  # keeps memory flat on large files
    frame = pd.DataFrame(columns)
    frame.insert(0, "step", np.asarray(step, dtype="int64"))
    return frame, np.asarray(times, dtype=float)


def vtype_lengths(path: str | Path) -> dict[str, float]:
    """Vehicle length (m) per vType id, from the ``<vType id length>`` elements of a SUMO routes
    or additional file (vTypes without ``length`` are left out)."""
    path = Path(path)
    lengths = {}
    elements = _iter_elements(path, ("routes", "additional"), "a SUMO routes or additional file")
    for event, elem in elements:
        if event == "end" and elem.tag == "vType":
            try:
                if elem.get("length") is not None:
                    lengths[elem.get("id", "")] = float(elem.get("length"))
            except ValueError:
                raise ImportFormatError(f"{path}: vType {elem.get('id')!r} has length {elem.get('length')!r}, not a number") from None
    return lengths


def _lengths_by_row(vtype: pd.Series, lengths: Mapping[str, float] | float, vtypes: str | Path | None, report: dict) -> np.ndarray:
    """Each row's vehicle length (m): from ``vtypes``, else the ``lengths`` mapping, else the float."""
    table = vtype_lengths(vtypes) if vtypes is not None else {}
    if isinstance(lengths, Mapping):
        table = {**{str(k): float(v) for k, v in lengths.items()}, **table}
        fallback = DEFAULT_LENGTH
    else:
        fallback = _check_positive("lengths", lengths)
    known = vtype.map(table)
    unknown = sorted(set(vtype[known.isna()].fillna("(none)")))
    if unknown:
        more = ", ..." if len(unknown) > 5 else ""
        report["notes"].append(f"vehicle length {fallback:g} m assumed for vType(s) {', '.join(unknown[:5])}{more}.")
    return known.fillna(fallback).to_numpy(dtype=float)


def _leaders_from_positions(df: pd.DataFrame, length: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Leader id, bumper-to-bumper gap (m) and leader speed (m/s) of every row: the next vehicle
    ahead on the same lane at the same step (NaN / '' when none)."""
    order = np.lexsort((df["pos"].to_numpy(), df["lane"].to_numpy(), df["step"].to_numpy()))
    step, lane = df["step"].to_numpy()[order], df["lane"].to_numpy()[order]
    pos, speed, vid = df["pos"].to_numpy()[order], df["speed"].to_numpy()[order], df["id"].to_numpy()[order]
    has = np.r_[(step[1:] == step[:-1]) & (lane[1:] == lane[:-1]), False]
    nxt = np.minimum(np.arange(len(order)) + 1, len(order) - 1)
    gap = np.where(has, pos[nxt] - length[order][nxt] - pos, np.nan)
    leader_speed = np.where(has, speed[nxt], np.nan)
    leader = np.where(has, vid[nxt], "")
    back = np.empty_like(order)
    back[order] = np.arange(len(order))
    return leader[back], gap[back], leader_speed[back]


def _add_leaders(df: pd.DataFrame, *, gap_range: float, lengths, vtypes, report: dict) -> None:
    """Set ``gap`` (m), ``leader_speed`` (m/s) and ``leader_id`` of every FCD row: from SUMO's
    leader attributes when the file has them, else from positions; NaN / '' beyond ``gap_range``."""
    if df["leaderID"].notna().any():
        has = df["leaderID"].fillna("").ne("").to_numpy()
        leader = df["leaderID"].fillna("").to_numpy()
        gap = np.where(has, pd.to_numeric(df["leaderGap"], errors="coerce"), np.nan)
        leader_speed = np.where(has, pd.to_numeric(df["leaderSpeed"], errors="coerce"), np.nan)
        report["leader_from"] = "leaderID/leaderGap attributes"
    else:
        length = _lengths_by_row(df["type"], lengths, vtypes, report)
        leader, gap, leader_speed = _leaders_from_positions(df, length)
        report["leader_from"] = "positions (same lane, same step)"
    far = ~(gap <= gap_range)
    overlaps = int((gap < 0).sum())
    if overlaps:
        report["notes"].append(f"{overlaps} row(s) of overlapping vehicles (collisions): gap recorded as 0.")
    df["gap"] = np.where(far, np.nan, np.maximum(gap, 0.0))
    df["leader_speed"] = np.where(far, np.nan, leader_speed)
    df["leader_id"] = np.where(far, "", leader)


def import_fcd(
    path: str | Path,
    *,
    by: str = "vehicle",
    gap_range: float = GAP_RANGE,
    lengths: Mapping[str, float] | float = DEFAULT_LENGTH,
    vtypes: str | Path | None = None,
) -> ImportResult:
    """Import SUMO FCD output (``sumo --fcd-output F``; plain or gzipped XML), streamed.

    ``by="vehicle"``: one driver per vehicle (``driver_id`` = vehicle id); ``by="type"``: one
    driver per vType (``driver_id`` = type id), each vehicle an episode. An episode is one
    vehicle's continuous presence; a gap in its timesteps starts a new one. ``episode_id`` is
    ``<file stem>:<vehicle>/epNNN`` so tables of several runs concatenate.

    ``t`` (s) from the timesteps' times; ``lane`` = the lane id's suffix (``highway_2`` → 2, SUMO's
    0 = rightmost); ``speed`` as written (m/s). ``position`` (m): the ``odometer`` attribute minus
    its first value when written (``--fcd-output.attributes``), else the sum of ``pos``
    differences while on one edge plus ``speed·dt`` for a step onto a new edge (SUMO's Euler
    update; exact on single-edge routes).

    The leader: when the file carries ``leaderID``/``leaderGap``/``leaderSpeed``
    (``--fcd-output.max-leader-distance D``, with D ≥ ``gap_range``), those are used, across edges.
    Unlike TraCI's ``getLeader``, FCD's ``leaderGap`` already includes the follower's minGap
    (SUMO 1.28: it equals leader pos − leader length − pos; the tests check this), so it is used as
    is. Otherwise the leader is the next vehicle ahead in the same lane at the same step among
    those in the file, its length from ``vtypes`` (a routes/additional file's ``<vType length>``),
    else ``lengths`` (m, per vType id, or one value for all). Gaps beyond ``gap_range`` m mean no
    leader (NaN); an overlap (a collision, gap < 0) is recorded as gap 0, as ``generate`` does.

    Precision: FCD rounds to ``--precision`` decimals (SUMO's default 2: 0.01 m/s speeds, so
    accelerations quantised to 0.1 m/s² at dt 0.1 s); write it with ``--precision 4`` or more
    for learning. Extra columns: ``vehicle_id``, ``vtype``, ``leader_id``.
    """
    path = Path(path)
    if by not in ("vehicle", "type"):
        raise DriverstyleError(f"by must be 'vehicle' or 'type', got {by!r}")
    gap_range = _check_positive("gap_range", gap_range)
    if not path.is_file():
        raise ImportFormatError(f"{path}: no such file")
    df, times = _parse_fcd(path)
    report = {"file": str(path), "format": "sumo-fcd", "rows_read": len(df), "notes": []}
    if len(np.unique(times)) < 2:
        raise ImportFormatError(f"{path}: FCD file with fewer than two timesteps")
    dt = float(np.round(np.median(np.diff(np.unique(times))), 9))
    for name in ("id", "speed", "pos", "lane"):
        if df[name].isna().all():
            raise ImportFormatError(f"{path}: FCD without the {name!r} attribute (mesoscopic or filtered output is not supported)")
    if by == "type" and df["type"].isna().any():
        raise ImportFormatError(f"{path}: by='type' needs every vehicle's 'type' attribute")
    off_lane = df["lane"].isna() | df["pos"].isna() | df["speed"].isna()
    df = df[~off_lane].reset_index(drop=True)
    for name in ("speed", "pos", "odometer"):
        df[name] = pd.to_numeric(df[name], errors="coerce")
    df["time"] = times[df["step"].to_numpy()]

    _add_leaders(df, gap_range=gap_range, lengths=lengths, vtypes=vtypes, report=report)

    df = df.sort_values(["id", "time"], kind="stable").reset_index(drop=True)
    vid, time = df["id"].to_numpy(), df["time"].to_numpy()
    index = np.round(time / dt).astype("int64")  # step number on the file's grid
    gap_in_time = ~_starts(vid) & (np.r_[0, np.diff(index)] != 1)
    episode = np.cumsum(_starts(vid) | gap_in_time)
    speed = df["speed"].to_numpy()
    df["accel"] = _accel(episode, index, speed, dt)
    edge = df["lane"].str.rsplit("_", n=1).str[0].to_numpy()
    if df["odometer"].notna().all():
        travelled = np.r_[0.0, np.diff(df["odometer"].to_numpy())]
    else:
        travelled = np.where(_starts(edge), speed * dt, np.r_[0.0, np.diff(df["pos"].to_numpy())])
    travelled[_starts(episode)] = 0.0
    df["position"] = pd.Series(travelled).groupby(episode).cumsum().to_numpy()
    df["lane_index"] = pd.to_numeric(df["lane"].str.rsplit("_", n=1).str[-1], errors="coerce")

    no_next = df["accel"].isna().to_numpy()
    bad_lane = df["lane_index"].isna().to_numpy() & ~no_next
    report["dropped_rows"] = {
        "off_lane": int(off_lane.sum()), "no_next_step": int(no_next.sum()), "lane_without_index": int(bad_lane.sum()),
    }
    report["episode_splits"] = {"time_gap": int(gap_in_time.sum())}
    keep = ~(no_next | bad_lane)
    df, episode = df[keep].reset_index(drop=True), episode[keep]

    vehicle = df["id"].astype(str)
    out = pd.DataFrame({
        "driver_id": vehicle if by == "vehicle" else df["type"].astype(str),
        "episode_id": _episode_ids(_stem(path) + ":" + vehicle, episode),
        "t": np.round(_since_first(df["time"].to_numpy(), episode), 9),
        "position": df["position"].to_numpy(),
        "lane": df["lane_index"].to_numpy(),
        "speed": df["speed"].to_numpy(),
        "accel": df["accel"].to_numpy(),
        "gap": df["gap"].to_numpy(),
        "leader_speed": df["leader_speed"].to_numpy(),
        "source": "fcd",
        "vehicle_id": vehicle.to_numpy(),
        "vtype": df["type"].fillna("").astype(str).to_numpy(),
        "leader_id": df["leader_id"].to_numpy(),
    })
    report["dt"] = dt
    return _finish(out, report, path)
