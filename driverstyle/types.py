"""Records, column names and exceptions shared by every stage of driverstyle.

Everything a user can get wrong raises a subclass of :class:`DriverstyleError`; the CLI turns
those into one line on stderr and exit status 2. Nothing in the library calls ``sys.exit``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

# --------------------------------------------------------------------------------------------
# Exceptions
# --------------------------------------------------------------------------------------------


class DriverstyleError(Exception):
    """Bad input: a file, field or value a user can fix. The message is one line."""


def one_line(exc: BaseException) -> str:
    """``Type: message`` of an exception on one line (the first line of its message), for reports
    of errors a user did not cause: a failed driver, a crash inside a library."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


class DriversFailedError(DriverstyleError):
    """Some drivers of a per-driver job (calibrate, profile) failed after their retries; every other
    driver's result is in ``results`` (the caller writes them). ``failed``: driver id → one line."""

    def __init__(self, what: str, failed: dict[str, str], results) -> None:
        self.failed = dict(failed)
        self.results = results
        names = sorted(self.failed)
        first = names[0]
        more = f" and {len(names) - 1} more ({', '.join(names[1:6])}{', …' if len(names) > 6 else ''})" if len(names) > 1 else ""
        super().__init__(f"{what}: driver {first!r} failed ({self.failed[first]}){more}")


class TableError(DriverstyleError):
    """A trajectory table that is unreadable or breaks the contract of docs/ARCHITECTURE.md."""


class ImportFormatError(TableError):
    """A file given to ``import`` that is not in the format it claims (not NGSIM, not FCD,
    missing columns, mixed units)."""


class StyleError(DriverstyleError):
    """An unknown style or an invalid style definition."""


class ScenarioError(DriverstyleError):
    """An unknown scenario or an invalid ``scenario.toml``."""


class ModelFileError(DriverstyleError):
    """A file that is not a driverstyle model, or one of an incompatible version."""


class UnknownDriverError(DriverstyleError):
    """A driver id or style the model does not know."""


class SimulationError(DriverstyleError):
    """The simulator could not set a scenario up as asked (e.g. vehicles that cannot be inserted)."""


# --------------------------------------------------------------------------------------------
# The trajectory table (docs/ARCHITECTURE.md)
# --------------------------------------------------------------------------------------------

#: Required columns and their kinds: "str", "float" or "int".
REQUIRED_COLUMNS: dict[str, str] = {
    "driver_id": "str",
    "episode_id": "str",
    "t": "float",  # s
    "position": "float",  # m along the route
    "lane": "int",  # 0 = rightmost
    "speed": "float",  # m/s
    "accel": "float",  # m/s², applied from t to t+dt
    "gap": "float",  # m bumper to bumper, NaN without a leader within GAP_RANGE
    "leader_speed": "float",  # m/s, NaN without a leader
}
OPTIONAL_COLUMNS: dict[str, str] = {
    "style": "str",
    "source": "str",
    "collision": "bool",
    # Platoon replay: a car's id within its recording, the id of the car ahead (empty: none),
    # and which recording (with them, ``t`` is on the recording's clock).
    "vehicle_id": "str",
    "leader_id": "str",
    "recording": "str",
    "reference_speed": "float",  # m/s, the speed limit of the road recorded on (driverstyle.desired_speed); NaN unknown
}

# Lane changes (issue 20): the optional columns a lane-change decision is learned from. Tables of
# the ``lane_changing`` scenario, FCD, NGSIM full files (``episodes="vehicles"``) and levelX
# (highD/exiD/inD) carry them; every reader and the later lane-change head use these names.

#: −1 right, 0 none, +1 left, on the row whose step the lane change starts (the row before the
#: one whose ``lane`` differs, as ``accel`` is the action applied from ``t`` to ``t+dt``).
LANE_CHANGE_COLUMN = "lane_change"
#: The two sides, in this order: the lane to the left (towards the median) and to the right.
LANE_SIDES: tuple[str, ...] = ("left", "right")
#: The neighbours a MOBIL-like decision weighs on each side: the new leader and the new follower.
NEIGHBOUR_ROLES: tuple[str, ...] = ("leader", "follower")


def lane_exists_column(side: str) -> str:
    """``left_lane_exists`` / ``right_lane_exists``: bool, whether that lane is there at the ego's position."""
    return f"{side}_lane_exists"


def neighbour_gap_column(side: str, role: str) -> str:
    """``<side>_<role>_gap``, m bumper to bumper: for the leader, its rear minus the ego's front;
    for the follower, the ego's rear minus its front. Negative when the neighbour is alongside
    (the two overlap along the road: the lane is blocked there). NaN when the lane does not
    exist or has no such vehicle within :data:`GAP_RANGE` (the table's ``gap`` convention)."""
    return f"{side}_{role}_gap"


def neighbour_speed_column(side: str, role: str) -> str:
    """``<side>_<role>_rel_speed``, m/s: the neighbour's speed minus the ego's (positive: it is
    faster); NaN exactly where the gap is NaN."""
    return f"{side}_{role}_rel_speed"


#: The neighbour columns, (gap, relative speed) per side and role, in a fixed order.
NEIGHBOUR_COLUMNS: tuple[str, ...] = tuple(
    name
    for side in LANE_SIDES
    for role in NEIGHBOUR_ROLES
    for name in (neighbour_gap_column(side, role), neighbour_speed_column(side, role))
)
#: Every lane-change column: the decision, whether each side's lane exists, the neighbours.
LANE_CHANGE_COLUMNS: tuple[str, ...] = (
    LANE_CHANGE_COLUMN, *(lane_exists_column(s) for s in LANE_SIDES), *NEIGHBOUR_COLUMNS,
)
OPTIONAL_COLUMNS.update(
    {LANE_CHANGE_COLUMN: "int", **{lane_exists_column(s): "bool" for s in LANE_SIDES},
     **{c: "float" for c in NEIGHBOUR_COLUMNS}}
)

#: True IDM parameters carried by tables from ``generate`` (names of :class:`IDMParams` fields).
IDM_COLUMNS: tuple[str, ...] = (
    "idm_accel",
    "idm_decel",
    "idm_tau",
    "idm_min_gap",
    "idm_desired_speed",
    "idm_delta",
)

GAP_RANGE = 200.0  # m; a leader farther than this counts as no leader

#: How a driver's desired speed carries over to other roads' limits (driverstyle.desired_speed).
DESIRED_SPEED_MODES: tuple[str, ...] = ("relative", "absolute")


# --------------------------------------------------------------------------------------------
# Records
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class IDMParams:
    """Parameters of the Intelligent Driver Model (Treiber et al., 2000), SI units."""

    accel: float  # a, maximum acceleration, m/s²
    decel: float  # b, comfortable deceleration, m/s² (positive)
    tau: float  # T, desired time headway, s
    min_gap: float  # s0, jam distance, m
    desired_speed: float  # v0, m/s
    delta: float = 4.0  # acceleration exponent, dimensionless

    #: (lower, upper) bounds a parameter must lie in; wider than any plausible driver.
    BOUNDS = {
        "accel": (0.05, 10.0),
        "decel": (0.05, 15.0),
        "tau": (0.05, 10.0),
        "min_gap": (0.0, 30.0),
        "desired_speed": (0.5, 70.0),
        "delta": (0.5, 20.0),
    }

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            lo, hi = self.BOUNDS[f.name]
            if not isinstance(value, (int, float)) or not math.isfinite(value) or not lo <= value <= hi:
                raise StyleError(f"IDM parameter {f.name}={value!r} is outside [{lo}, {hi}]")

    def as_columns(self) -> dict[str, float]:
        """The ``idm_*`` columns of a trajectory table."""
        return {f"idm_{f.name}": float(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_columns(cls, row) -> "IDMParams":
        """Inverse of :meth:`as_columns`; ``row`` is a mapping with the ``idm_*`` keys."""
        return cls(**{f.name: float(row[f"idm_{f.name}"]) for f in fields(cls)})


#: The vType of a vehicle a policy drives (or any stand-in whose IDM never acts): SUMO and
#: highway-env never apply its IDM, so only its length and an admissible v0 matter.
POLICY_VTYPE_IDM = IDMParams(accel=1.5, decel=2.5, tau=1.5, min_gap=2.5, desired_speed=30.0)


@dataclass(frozen=True)
class LaneChangeParams:
    """A driver's discretionary lane changes: MOBIL (Kesting, Treiber & Helbing, 2007) with the
    keep-right bias of its asymmetric form. A change is made when the driver's own acceleration
    gain plus ``politeness`` times its old and new followers' gains exceeds ``threshold``, where
    ``right_bias`` is added to the incentive of a change to the right and taken off one to the
    left. The safe braking limit and the decision interval are the scenario's (``[mobil]``).

    A style without these (``None``) makes no discretionary lane changes (``keep_speed``)."""

    politeness: float  # p, dimensionless in [0, 1]
    threshold: float  # Δa_th, m/s², > 0
    right_bias: float = 0.0  # Δa_bias, m/s², ≥ 0

    #: (lower, upper) bounds, each included.
    BOUNDS = {"politeness": (0.0, 1.0), "threshold": (1e-3, 5.0), "right_bias": (0.0, 5.0)}

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            lo, hi = self.BOUNDS[f.name]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or not lo <= value <= hi:
                raise StyleError(f"lane_change.{f.name}={value!r} is outside [{lo:g}, {hi:g}]")

    def as_columns(self) -> dict[str, float]:
        """The ``lc_*`` columns of a ``generate`` table (the driver's true parameters)."""
        return {f"lc_{f.name}": float(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_columns(cls, row) -> "LaneChangeParams | None":
        """Inverse of :meth:`as_columns`; ``row`` is a mapping with the ``lc_*`` keys, NaN (a
        driver without discretionary lane changes) giving None."""
        values = {f.name: float(row[f"lc_{f.name}"]) for f in fields(cls)}
        return None if any(math.isnan(v) for v in values.values()) else cls(**values)


#: The ``lc_*`` columns of tables from ``generate --scenario lane_changing``: each driver's true
#: :class:`LaneChangeParams`, NaN for a driver without discretionary lane changes.
LC_COLUMNS: tuple[str, ...] = ("lc_politeness", "lc_threshold", "lc_right_bias")


@dataclass(frozen=True)
class Style:
    """A style: an IDM prototype, its lane-change parameters (None: no discretionary changes)
    and the relative spread of its drivers around both."""

    name: str
    prototype: IDMParams
    jitter: float = 0.05  # relative standard deviation between drivers, dimensionless
    lane_change: LaneChangeParams | None = None

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").replace("-", "").isalnum():
            raise StyleError(f"style name {self.name!r} must be letters, digits, '_' or '-'")
        if not math.isfinite(self.jitter) or not 0.0 <= self.jitter <= 0.5:
            raise StyleError(f"style {self.name}: jitter={self.jitter!r} is outside [0, 0.5]")
        if self.lane_change is not None and not isinstance(self.lane_change, LaneChangeParams):
            raise StyleError(f"style {self.name}: lane_change must be LaneChangeParams or None, got {self.lane_change!r}")


@dataclass(frozen=True)
class Driver:
    """One driver: an id, its style, its own IDM parameters and lane-change parameters (None:
    no discretionary lane changes)."""

    driver_id: str
    style: str
    params: IDMParams
    lane_change: LaneChangeParams | None = None

    def __post_init__(self) -> None:
        if not self.driver_id:
            raise StyleError("driver_id must not be empty")
