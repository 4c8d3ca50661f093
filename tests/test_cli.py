"""The command line: outputs, JSON shape, and one-line errors with exit status 2."""

import json
import subprocess
import sys

import pytest

from driverstyle.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "demos.parquet"
    assert main(["generate", "--drivers-per-style", "1", "--episodes", "1", "--duration", "5", "--out", str(path), "--quiet"]) == 0
    return path


def test_stats_json_has_the_design_keys(capsys, demos):
    code, out, _ = run(capsys, "stats", str(demos), "--by", "style", "--json")
    assert code == 0
    rows = json.loads(out)
    assert [r["group"] for r in rows] == ["aggressive", "conservative", "keep_speed"]
    for r in rows:
        assert {"group", "episodes", "avg_speed", "mean_gap", "total_distance", "collisions"} <= set(r)
        assert r["episodes"] == 1 and r["collisions"] == 0
    code, out, _ = run(capsys, "stats", str(demos), "--by", "driver")
    assert code == 0 and "aggressive_00" in out


def one_line_error(err, *words):
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for w in words:
        assert w in lines[0], (w, lines[0])


def test_unknown_style_lists_the_valid_ones(capsys, tmp_path):
    out = tmp_path / "x.parquet"
    code, _, err = run(capsys, "generate", "--styles", "aggressive,sleepy", "--out", str(out))
    assert code == 2
    one_line_error(err, "'sleepy'", "aggressive", "conservative", "keep_speed")
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_unknown_scenario_lists_the_valid_ones(capsys, tmp_path):
    code, _, err = run(capsys, "generate", "--scenario", "roundabout", "--out", str(tmp_path / "x.parquet"))
    assert code == 2
    one_line_error(err, "'roundabout'", "car_following")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "body, words",
    [
        ("[styles.timid]\naccel = 1.0\ndecel = 1.5\ntau = 2.5\nmin_gap = 4.0\n", ["missing parameter 'desired_speed'"]),
        ("[styles.timid]\naccel = -1.0\ndecel = 1.5\ntau = 2.5\nmin_gap = 4.0\ndesired_speed = 24.0\n", ["accel=-1.0", "positive"]),
        ("[styles.timid\n", ["not valid TOML"]),
    ],
)
def test_bad_style_file(capsys, tmp_path, body, words):
    style_file = tmp_path / "styles.toml"
    style_file.write_text(body)
    out = tmp_path / "x.parquet"
    code, _, err = run(capsys, "generate", "--style-file", str(style_file), "--out", str(out))
    assert code == 2
    one_line_error(err, str(style_file), *words)
    assert not out.exists()


def test_user_style_is_generated(capsys, tmp_path):
    style_file = tmp_path / "styles.toml"
    style_file.write_text(
        "[styles.timid]\naccel = 1.0\ndecel = 1.5\ntau = 2.5\nmin_gap = 4.0\ndesired_speed = 24.0\ndelta = 4.0\njitter = 0.1\n"
    )
    out = tmp_path / "t.parquet"
    code, _, _ = run(capsys, "generate", "--style-file", str(style_file), "--drivers-per-style", "2", "--episodes", "1", "--duration", "3", "--out", str(out), "--quiet")
    assert code == 0
    code, text, _ = run(capsys, "stats", str(out), "--json")
    assert [r["group"] for r in json.loads(text)] == ["timid"]


def test_stats_rejects_unreadable_and_malformed_tables(capsys, tmp_path, demos):
    junk = tmp_path / "junk.parquet"
    junk.write_text("hello")
    code, _, err = run(capsys, "stats", str(junk))
    assert code == 2
    one_line_error(err, str(junk), "not a readable Parquet")

    import pandas as pd

    bad = tmp_path / "bad.csv"
    pd.read_parquet(demos).drop(columns="speed").to_csv(bad, index=False)
    code, _, err = run(capsys, "stats", str(bad))
    assert code == 2
    one_line_error(err, str(bad), "missing required column(s) speed")


def test_console_script_exit_status_and_help():
    done = subprocess.run([sys.executable, "-m", "driverstyle.cli", "stats", "/nonexistent.parquet"], capture_output=True, text=True)
    assert done.returncode == 2 and "no such file" in done.stderr
    done = subprocess.run(["driverstyle", "generate", "--help"], capture_output=True, text=True)
    assert done.returncode == 0 and "--drivers-per-style" in done.stdout
