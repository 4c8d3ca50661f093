"""The trajectory table's reader and validator."""

import numpy as np
import pandas as pd
import pytest

from driverstyle.table import read_table, validate_table, write_table
from driverstyle.types import TableError


def table(n=5, dt=0.1):
    return pd.DataFrame({
        "driver_id": "d1", "episode_id": "e1", "t": np.arange(n) * dt, "position": np.arange(n) * 2.0,
        "lane": 1, "speed": 20.0, "accel": 0.0, "gap": 30.0, "leader_speed": 20.0,
    })


def test_round_trip_parquet_and_csv(tmp_path):
    t = table()
    t["extra"] = "kept"
    for name in ("a.parquet", "a.csv"):
        write_table(t, tmp_path / name)
        back = read_table(tmp_path / name)
        assert list(back["extra"]) == ["kept"] * 5
        np.testing.assert_allclose(back["t"], t["t"])


@pytest.mark.parametrize(
    "change, words",
    [
        (lambda t: t.drop(columns="gap"), "missing required column(s) gap"),
        (lambda t: t.assign(speed=[20, np.nan, 20, 20, 20]), "'speed' has NaN"),
        (lambda t: t.assign(gap=[30, 30, -1, 30, 30]), "'gap' is negative"),
        (lambda t: t.assign(t=[0, 0.1, 0.3, 0.2, 0.4]), "'t' is not increasing"),
        (lambda t: t.assign(t=[0, 0.1, 0.2, 0.35, 0.45]), "time step varies"),
        (lambda t: t.assign(speed=["a", 1, 1, 1, 1]), "'speed' is not numeric"),
    ],
)
def test_bad_tables_are_rejected_naming_column_and_row(change, words):
    with pytest.raises(TableError) as err:
        validate_table(change(table()), "x.parquet")
    message = str(err.value)
    assert message.startswith("x.parquet:") and words in message and "\n" not in message


def test_bad_row_is_named():
    with pytest.raises(TableError, match=r"row 2 .*t=0.2"):
        validate_table(table().assign(gap=[30, 30, -1, 30, 30]), "x")


def test_unreadable_files(tmp_path):
    bad = tmp_path / "bad.parquet"
    bad.write_bytes(b"not parquet at all")
    with pytest.raises(TableError, match="not a readable Parquet"):
        read_table(bad)
    with pytest.raises(TableError, match="no such file"):
        read_table(tmp_path / "missing.parquet")


def test_failed_write_leaves_nothing(tmp_path):
    out = tmp_path / "out.parquet"
    with pytest.raises(TableError):
        write_table(table().drop(columns="speed"), out)
    assert list(tmp_path.iterdir()) == []
