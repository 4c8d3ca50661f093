"""The command line: outputs, JSON shape, and one-line errors with exit status 2."""

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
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


README = Path(__file__).resolve().parents[1] / "README.md"


def _subcommands():
    from driverstyle.cli import build_parser

    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return sub.choices


def _readme_synopses() -> dict[str, str]:
    """Per command, the text of its synopsis lines in the README's code blocks (from a line
    ``driverstyle CMD`` to the next ``driverstyle`` line or the block's end)."""
    synopses: dict[str, str] = {}
    blocks, block, language = [], None, None
    for line in README.read_text().splitlines():
        if line.startswith("```"):
            if block is None:
                block, language = [], line[3:].strip()
            else:
                if not language:
                    blocks.append(block)
                block = None
        elif block is not None:
            block.append(line)
    for block in blocks:
        command = None
        for line in block:
            first = re.match(r"driverstyle (\w+)", line)
            if first:
                command = first.group(1)
            elif not line.startswith(" "):
                command = None
            if command:
                synopses[command] = synopses.get(command, "") + " " + line.split("#")[0]
    return synopses


@pytest.mark.parametrize("command", sorted(_subcommands()))
def test_every_flag_of_a_command_is_in_its_readme_synopsis(command):
    synopsis = _readme_synopses().get(command)
    assert synopsis, f"README.md has no synopsis block for `driverstyle {command}`"
    missing = []
    for action in _subcommands()[command]._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        flags = [s for s in action.option_strings if s.startswith("--")]
        if flags and not any(re.search(re.escape(f) + r"(?![\w-])", synopsis) for f in flags):
            missing.append(flags[0])
        for choice in action.choices or ():
            if not re.search(rf"(?<![\w-]){re.escape(str(choice))}(?![\w-])", synopsis):
                missing.append(f"{flags[0] if flags else action.dest} {choice}")
    assert not missing, f"`driverstyle {command}` takes {', '.join(missing)}, not in its README synopsis"


@pytest.mark.parametrize("command", sorted(_subcommands()))
def test_help_shows_each_default_once(command, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")  # argparse wraps at the terminal's width
    text = _subcommands()[command].format_help()
    options = re.split(r"\n(?=  -)", text.split("options:", 1)[1])  # one entry per option
    assert len(options) > 1
    for option in options:
        assert option.count("(default:") <= 1, option
        assert "(default: None)" not in option and "(default: False)" not in option, option


def _out_of_range(valid) -> str:
    """A command-line value just outside ``valid``."""
    if valid.low is not None:
        return str(int(valid.low) - 1 if valid.integer else (valid.low if valid.low_open else valid.low - 0.5))
    return str(int(valid.high) + 1 if valid.integer else valid.high + 0.5)


def _ranged_flags():
    """(command, flag, range) of every flag checked by a Range; and every int/float flag left unchecked."""
    ranged, unchecked = [], []
    for command, parser in sorted(_subcommands().items()):
        for action in parser._actions:
            flag = next((s for s in action.option_strings if s.startswith("--")), None)
            if action.type in (int, float):
                unchecked.append(f"{command} {flag}")
            elif hasattr(action.type, "valid"):
                ranged.append((command, flag, action.type.valid))
    return ranged, unchecked


def test_every_count_flag_of_every_command_is_range_checked():
    ranged, unchecked = _ranged_flags()
    assert not unchecked, f"flags parsed as bare int/float, with no range: {unchecked}"
    names = {f"{c} {f}" for c, f, _ in ranged}
    for expected in ("generate --drivers-per-style", "generate --episodes", "train --epochs", "train --styles", "drive --controlled",
                     "drive --episodes", "crosscheck --episodes", "calibrate --workers", "batch --workers", "batch --timeout",
                     "report --episodes", "demo --seed", "train --batch-size", "train --history"):
        assert expected in names, expected


@pytest.mark.parametrize("command, flag, valid", _ranged_flags()[0], ids=lambda v: v if isinstance(v, str) else "")
def test_an_out_of_range_flag_is_refused_as_typed_with_its_range(capsys, command, flag, valid):
    value = _out_of_range(valid)
    with pytest.raises(SystemExit) as exit_:
        main([command, f"{flag}={value}"])
    assert exit_.value.code == 2
    one_line_error(capsys.readouterr().err, f"driverstyle {command}: error: argument {flag}: must be {valid.describe()}, got '{value}'")


@pytest.mark.parametrize(
    "argv, words",
    [
        (["train", "t.parquet", "--out", "m.pt", "--algo", "gail", "--env-steps", "2000"], "argument --env-steps: must be a whole number ≥ 2001, got '2000'"),
        (["generate", "--episodes", "two", "--out", "x.parquet"], "argument --episodes: must be a whole number ≥ 1, got 'two'"),
        (["train", "t.parquet", "--out", "m.pt", "--shared-sizes", "64", "0"], "argument --shared-sizes: must be a whole number ≥ 1, got '0'"),
        (["generate", "--duration", "nan", "--out", "x.parquet"], "argument --duration: must be a number > 0, got 'nan'"),
        (["train", "t.parquet", "--out", "m.pt", "--k", "1.5"], "argument --k: must be a number in [0, 1], got '1.5'"),
    ],
)
def test_flag_errors_name_the_flag_and_the_range(capsys, argv, words):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    one_line_error(capsys.readouterr().err, words)


@pytest.mark.parametrize(
    "algo, styles, words",
    [("infogail", "1", ["--styles must be a whole number ≥ 2", "got 1"]), ("bc", "2", ["--styles N goes with --algo stylebc", "not bc"])],
)
def test_train_styles_errors_name_the_flag_not_the_library_argument(capsys, demos, tmp_path, algo, styles, words):
    code, _, err = run(capsys, "train", str(demos), "--out", str(tmp_path / "m.pt"), "--algo", algo, "--styles", styles)
    assert code == 2
    one_line_error(err, *words)
    assert "n_codes" not in err and "n_styles" not in err


@pytest.fixture(scope="module")
def not_models(tmp_path_factory):
    folder = tmp_path_factory.mktemp("not_models")
    (folder / "text.pt").write_text("driver_id,episode_id\nd1,e1\n")
    (folder / "random.pt").write_bytes(np.random.default_rng(0).bytes(4096))
    return folder


@pytest.mark.parametrize("name", ["text.pt", "random.pt"])
@pytest.mark.parametrize("command", ["drive", "evaluate", "identify", "crosscheck", "report"])
def test_a_file_that_is_not_a_model_gives_one_short_line(capsys, demos, not_models, tmp_path, command, name):
    model = str(not_models / name)
    argv = {
        "drive": ["drive", model, "--all", "--out", str(tmp_path / "r.parquet"), "--quiet"],
        "evaluate": ["evaluate", model, str(demos)],
        "identify": ["identify", model, str(demos)],
        "crosscheck": ["crosscheck", model, "--out", str(tmp_path / "cc"), "--quiet"],
        "report": ["report", "--demos", str(demos), "--model", model, "--no-bc", "--out", str(tmp_path / "rep")],
    }[command]
    code, _, err = run(capsys, *argv)
    assert code == 2
    one_line_error(err, f"driverstyle {command}: error: {model}: not a driverstyle model file")
    assert len(err) < 200 and "weights" not in err.lower() and "torch.load" not in err, err
    assert list(tmp_path.iterdir()) == []
