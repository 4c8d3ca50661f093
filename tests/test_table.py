"""The trajectory table's reader and validator."""

import os
import re
import stat

import numpy as np
import pandas as pd
import pytest

from driverstyle.table import atomic_write, read_table, validate_table, write_table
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


@pytest.mark.parametrize(
    "change, words",
    [
        (lambda t: t.assign(gap=[30, np.inf, 30, 30, 30]), "'gap' is infinite at row 1"),
        (lambda t: t.assign(leader_speed=[20, 20, np.inf, 20, 20]), "'leader_speed' is infinite at row 2"),
        (lambda t: t.assign(leader_speed=[20, 20, -1, 20, 20]), "'leader_speed' is negative at row 2"),
        (lambda t: t.assign(gap=[30, -np.inf, 30, 30, 30]), "'gap' is infinite at row 1"),
    ],
)
def test_infinite_gaps_and_leader_speeds_are_refused(change, words):
    with pytest.raises(TableError, match=re.escape(words)):
        validate_table(change(table()), "x.parquet")


def test_no_leader_is_still_nan_gap_and_nan_leader_speed():
    t = table().assign(gap=[30, np.nan, 30, 30, 30], leader_speed=[20, np.nan, 20, 20, 20])
    assert validate_table(t, "x")["gap"].isna().sum() == 1


def _entry_points():
    """Every public function that takes a table, called with a bad one (the model is never reached)."""
    from driverstyle.calibrate import calibrate
    from driverstyle.evaluate import evaluate
    from driverstyle.identify import identify
    from driverstyle.learn.finetune import finetune_replay
    from driverstyle.learn.gail import train_adversarial
    from driverstyle.learn.profile import profile
    from driverstyle.learn.train import train
    from driverstyle.metrics import episode_stats, group_stats
    from driverstyle.replay import leader_replay

    return {
        "train": lambda t: train(t, progress=False),
        "train_adversarial": lambda t: train_adversarial(t, algo="gail", env=None, progress=False),
        "finetune_replay": lambda t: finetune_replay(None, t),
        "calibrate": lambda t: calibrate(t, progress=False),
        "evaluate": lambda t: evaluate("model.pt", t, progress=False),
        "identify": lambda t: identify(None, t),
        "profile": lambda t: profile(None, t),
        "leader_replay": lambda t: leader_replay(t, model=None, progress=False),
        "episode_stats": episode_stats,
        "group_stats": lambda t: group_stats(t, by="driver"),
    }


@pytest.mark.parametrize("name", ["train", "train_adversarial", "finetune_replay", "calibrate", "evaluate", "identify",
                                  "profile", "leader_replay", "episode_stats", "group_stats"])
@pytest.mark.parametrize(
    "change, words",
    [
        # One NaN speed used to turn train's normalisation into NaN without a word.
        (lambda t: t.assign(speed=[20, np.nan, 20, 20, 20]), "column 'speed' has NaN or inf at row 1"),
        (lambda t: t.assign(gap=[30, np.inf, 30, 30, 30]), "column 'gap' is infinite at row 1"),
        (lambda t: t.assign(leader_speed=[20, 20, np.inf, 20, 20]), "column 'leader_speed' is infinite at row 2"),
    ],
)
def test_the_python_api_checks_its_table_as_the_cli_does(name, change, words):
    with pytest.raises(TableError) as err:
        _entry_points()[name](change(table()))
    assert str(err.value).startswith(f"the table given to {name}(): {words}")


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o027, 0o640), (0o077, 0o600)])
def test_outputs_get_the_mode_the_umask_gives(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        write_table(table(), tmp_path / "t.parquet")
        atomic_write(tmp_path / "note.txt", lambda tmp: tmp.write_text("x"))
        (tmp_path / "plain.txt").write_text("x")  # what an ordinary write gets
    finally:
        os.umask(old)
    for name in ("t.parquet", "note.txt", "plain.txt"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == mode, name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["note.txt", "plain.txt", "t.parquet"]  # no temporary left


def test_an_unknown_optional_label_is_allowed_and_a_missing_id_is_not(tmp_path):
    # The API's callers pass style=None for "no labels"; a CSV reads an empty label as NaN.
    t = table().assign(style=[None, "a", "a", None, "a"])
    back = validate_table(t, "x")
    assert back["style"].isna().sum() == 2 and set(back["style"].dropna()) == {"a"}
    t.assign(style="").to_csv(tmp_path / "t.csv", index=False)
    assert read_table(tmp_path / "t.csv")["style"].isna().all()
    with pytest.raises(TableError, match="column 'driver_id' is empty at row 1"):
        validate_table(table().assign(driver_id=["d1", None, "d1", "d1", "d1"]), "x")
