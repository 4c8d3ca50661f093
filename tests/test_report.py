"""The HTML report: numbers from report.json, valid figures, optional sections, one-line errors."""

import json
import re
from html.parser import HTMLParser
from pathlib import Path

import pandas as pd
import pytest

from driverstyle.cli import main
from driverstyle.report import build_report, fmt

NUMBER = re.compile(r"(?<![\w.])[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?(?![\w.])")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class _Page(HTMLParser):
    """Text outside <style>/<script>, the tables as lists of rows of cell texts, and the <img> sources."""

    def __init__(self):
        super().__init__()
        self.text, self.tables, self.images = [], [], []
        self._skip = False
        self._cell = None

    def handle_starttag(self, tag, attrs):
        if tag in ("style", "script"):
            self._skip = True
        elif tag == "table":
            self.tables.append([])
        elif tag == "tr" and self.tables:
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = []
        elif tag == "img":
            self.images.append(dict(attrs)["src"])

    def handle_endtag(self, tag):
        if tag in ("style", "script"):
            self._skip = False
        elif tag in ("td", "th") and self._cell is not None:
            self.tables[-1][-1].append("".join(self._cell))
            self._cell = None

    def handle_data(self, data):
        if self._skip:
            return
        self.text.append(data)
        if self._cell is not None:
            self._cell.append(data)


def parse(path):
    page = _Page()
    page.feed(path.read_text(encoding="utf-8"))
    return page


def walk(value):
    """Every scalar of a JSON value."""
    if isinstance(value, dict):
        for v in value.values():
            yield from walk(v)
    elif isinstance(value, list):
        for v in value:
            yield from walk(v)
    else:
        yield value


def json_tables(report):
    return [b for s in report["sections"] for b in s["blocks"] if b["type"] == "table"]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    from driverstyle.calibrate import calibrate, write_profiles
    from driverstyle.crosscheck import crosscheck, write_crosscheck
    from driverstyle.generate import generate_to_file
    from driverstyle.learn.model import TrainConfig, save
    from driverstyle.learn.train import train

    root = tmp_path_factory.mktemp("report")
    result = generate_to_file(root / "demos.parquet", drivers_per_style=1, episodes=2, duration=6.0, seed=0, progress=False)
    model = train(result.table, config=TrainConfig(epochs=3), progress=False)
    save(model, root / "model.pt")
    write_profiles(calibrate(result.table, workers=1, maxiter=3, popsize=4, progress=False), root / "profiles.xml")
    write_crosscheck(*crosscheck(model, episodes=1, duration=6.0, progress=False), root / "crosscheck")
    return root


@pytest.fixture(scope="module")
def full(inputs):
    page = build_report(demos=inputs / "demos.parquet", model=inputs / "model.pt", profiles=inputs / "profiles.json",
                        crosscheck=inputs / "crosscheck", out=inputs / "full", rollout_episodes=1)
    return page, json.loads((page.parent / "report.json").read_text())


def test_every_number_on_the_page_comes_from_report_json(full):
    page, report = full
    parsed = parse(page)
    allowed = {fmt(v) for v in walk(report) if isinstance(v, (int, float)) and not isinstance(v, bool)}
    allowed |= {tok for v in walk(report) if isinstance(v, str) for tok in NUMBER.findall(v)}
    stray = {tok for tok in NUMBER.findall(" ".join(parsed.text)) if tok not in allowed}
    assert not stray, f"numbers on the page that report.json does not hold: {sorted(stray)[:10]}"
    # ... and every table of report.json is on the page, cell by cell, in order.
    tables = json_tables(report)
    assert len(parsed.tables) == len(tables)
    for html_table, block in zip(parsed.tables, tables):
        assert html_table[0] == block["columns"]
        assert html_table[1:] == [[fmt(v) for v in row] for row in block["rows"]], block["title"]


def test_sections_and_their_content(full):
    page, report = full
    ids = [s["id"] for s in report["sections"]]
    assert ids == ["data", "reproduction", "timeseries", "embedding", "calibration", "crosscheck", "provenance"]
    titles = {b["title"]: b for b in json_tables(report)}
    per_style = next(b for s in report["sections"] if s["id"] == "reproduction" for b in s["blocks"]
                     if b["type"] == "table" and b["title"] == "Per style")
    assert {(r[0], r[1]) for r in per_style["rows"]} == {(s, src) for s in ("aggressive", "conservative", "keep_speed")
                                                         for src in ("expert", "Style BC", "BC")}
    assert len(titles["crosscheck.json"]["rows"]) == 3
    versions = dict(titles["Versions"]["rows"])
    assert {"driverstyle", "SUMO (libsumo)", "highway-env", "torch"} <= set(versions)
    hashes = titles["Input files"]["rows"]
    assert {r[0] for r in hashes} == {"demos", "model", "profiles", "crosscheck"}
    assert all(re.fullmatch(r"[0-9a-f]{64}", r[2]) for r in hashes)


def test_figures_are_valid_png_files_beside_the_page(full):
    from PIL import Image

    page, report = full
    figures = [b["file"] for s in report["sections"] for b in s["blocks"] if b["type"] == "figure"]
    assert len(figures) >= 6  # 3 time series, embedding, 2 calibration
    assert parse(page).images == figures
    for name in figures:
        path = page.parent / name
        assert path.read_bytes()[:8] == PNG_MAGIC, name
        with Image.open(path) as im:
            im.verify()
        with Image.open(path) as im:
            assert im.format == "PNG" and im.size[0] >= 600 and im.size[1] >= 300


def test_missing_optional_inputs_remove_their_sections(inputs, capsys):
    out = inputs / "minimal"
    code = main(["report", "--demos", str(inputs / "demos.parquet"), "--model", str(inputs / "model.pt"),
                 "--out", str(out), "--episodes", "1", "--no-bc"])
    assert code == 0, capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert [s["id"] for s in report["sections"]] == ["data", "reproduction", "timeseries", "embedding", "provenance"]
    text = (out / "index.html").read_text(encoding="utf-8")
    assert "Calibration" not in text and "Cross-simulator" not in text and "<td>BC</td>" not in text
    assert not list(out.glob("fig_calibration*"))


@pytest.mark.parametrize("case", ["no model", "not a model", "no demos", "no crosscheck.json", "bad profiles"])
def test_bad_input_exits_2_with_one_line(inputs, tmp_path, capsys, case):
    demos, model = str(inputs / "demos.parquet"), str(inputs / "model.pt")
    args = {
        "no model": ["--demos", demos, "--model", str(tmp_path / "missing.pt")],
        "not a model": ["--demos", demos, "--model", demos],
        "no demos": ["--demos", str(tmp_path / "missing.parquet"), "--model", model],
        "no crosscheck.json": ["--demos", demos, "--model", model, "--crosscheck", str(tmp_path)],
        "bad profiles": ["--demos", demos, "--model", model, "--profiles", demos],
    }[case]
    code = main(["report", *args, "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and err.startswith("driverstyle report: error:")
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------------------------
# Out of sample, leader replay for recorded data, the training table's hash, the module split
# --------------------------------------------------------------------------------------------


def test_rollouts_use_no_seed_of_a_training_episode(inputs, full):
    """The CLI defaults (seed 0, as generate's) would drive the training episodes again."""
    from driverstyle.generate import episode_seed
    from driverstyle.learn.model import load
    from driverstyle.table import read_table

    _, report = full
    training = set(read_table(inputs / "demos.parquet")["seed"].astype(int))
    repro = report["reproduction"]
    assert repro["mode"] == "free driving" and repro["requested_seed"] == 0 and repro["out_of_sample"] is True
    model = load(inputs / "model.pt")
    # The seeds recorded are those drive() derives from the rollout seed, one per driver and episode...
    assert repro["episode_seeds"] == {d: [episode_seed(repro["rollout_seed"], model.driver_index(d), 0)] for d in model.driver_ids}
    used = {s for seeds in repro["episode_seeds"].values() for s in seeds}
    assert len(used) == 3 and not used & training and repro["training_seeds"] == len(training) == 6
    # ... and seed 0 itself would have replayed training episodes (the defect this guards against).
    assert {episode_seed(0, model.driver_index(d), 0) for d in model.driver_ids} <= training
    assert repro["rollout_seed"] != 0
    text = (inputs / "full" / "index.html").read_text(encoding="utf-8")
    assert "Out of sample" in text and f"the rollouts use seed {repro['rollout_seed']}" in text


def test_table_sha256_is_the_content_whatever_the_file(inputs, tmp_path):
    from driverstyle.learn.model import load
    from driverstyle.table import read_table, table_sha256

    table = read_table(inputs / "demos.parquet")
    digest = table_sha256(table)
    assert load(inputs / "model.pt").table_sha256 == digest  # train() kept it in the model file
    table.to_csv(tmp_path / "demos.csv", index=False)
    episodes = list(reversed(table["episode_id"].unique()))
    shuffled = pd.concat([table[table["episode_id"] == e] for e in episodes])[list(reversed(table.columns))]
    assert table_sha256(read_table(tmp_path / "demos.csv")) == table_sha256(shuffled) == digest
    changed = table.copy()
    changed.loc[5, "speed"] += 1e-9
    assert table_sha256(changed) != digest
    assert table_sha256(table.drop(columns="style")) != digest


def test_report_warns_when_the_demos_are_not_the_training_table(inputs, tmp_path, capsys):
    import torch

    from driverstyle.learn.model import load
    from driverstyle.table import read_table, write_table

    other = tmp_path / "other.parquet"
    table = read_table(inputs / "demos.parquet")
    write_table(table[table["episode_id"].str.endswith("ep000")], other)
    args = ["report", "--model", str(inputs / "model.pt"), "--episodes", "1", "--no-bc"]
    assert main([*args, "--demos", str(other), "--out", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("driverstyle report: warning:") and "is not the table" in err[0]
    report = json.loads((tmp_path / "a" / "report.json").read_text())
    assert report["checks"]["demos_is_training_table"] is False and len(report["warnings"]) == 1
    assert report["reproduction"]["out_of_sample"] is None  # the other table's seeds say nothing about training
    assert "Warning: " in (tmp_path / "a" / "index.html").read_text(encoding="utf-8")
    # The training table itself: no warning.
    assert main([*args, "--demos", str(inputs / "demos.parquet"), "--out", str(tmp_path / "b")]) == 0
    assert capsys.readouterr().err == ""
    assert json.loads((tmp_path / "b" / "report.json").read_text())["checks"]["demos_is_training_table"] is True
    # A model file written before the hash was kept loads (as None) and cannot be checked: said so.
    payload = torch.load(inputs / "model.pt", weights_only=True)
    del payload["table_sha256"]
    torch.save(payload, tmp_path / "old.pt")
    assert load(tmp_path / "old.pt").table_sha256 is None
    assert main(["report", "--model", str(tmp_path / "old.pt"), "--episodes", "1", "--no-bc", "--demos", str(inputs / "demos.parquet"),
                 "--out", str(tmp_path / "c")]) == 0
    assert "records no training-table hash" in capsys.readouterr().err


@pytest.fixture(scope="module")
def ngsim_report(tmp_path_factory):
    """A Style BC model of two NGSIM drivers (the repository's I-80 extract) and its report."""
    from driverstyle.importers import import_ngsim
    from driverstyle.learn.model import TrainConfig, save
    from driverstyle.learn.train import train
    from driverstyle.table import write_table

    root = tmp_path_factory.mktemp("ngsim_report")
    table = import_ngsim(Path(__file__).resolve().parents[1] / "data/ngsim_i80_0400_0415_pairs.parquet").table
    table = table[table["driver_id"].isin(sorted(table["driver_id"].unique())[:2])]
    write_table(table, root / "ngsim.parquet")
    save(train(table, config=TrainConfig(epochs=3), progress=False), root / "model.pt")
    page = build_report(demos=root / "ngsim.parquet", model=root / "model.pt", out=root / "report", rollout_episodes=1)
    return root, page, json.loads((page.parent / "report.json").read_text())


def test_recorded_drivers_are_reproduced_by_leader_replay(ngsim_report):
    from driverstyle.learn.model import load
    from driverstyle.replay import leader_replay, replay_metrics
    from driverstyle.table import read_table

    root, page, report = ngsim_report
    assert report["reproduction"]["mode"] == "leader replay" and report["reproduction"]["sources"] == ["ngsim"]
    blocks = {b.get("title"): b for s in report["sections"] if s["id"] == "reproduction" for b in s["blocks"]}
    assert "Leader replay, all drivers" in blocks and "Rollouts" not in blocks
    per_driver = blocks["Per driver"]
    columns = per_driver["columns"]
    expected = replay_metrics(leader_replay(read_table(root / "ngsim.parquet"), model=load(root / "model.pt"), progress=False))
    rows = {r[0]: dict(zip(columns, r)) for r in per_driver["rows"] if r[1] == "Style BC"}
    assert set(rows) == set(expected.index)
    for driver, m in expected.iterrows():
        assert rows[driver]["spacing RMSE (m)"] == pytest.approx(m["spacing_rmse"], rel=1e-9)
        assert rows[driver]["speed RMSE (m/s)"] == pytest.approx(m["speed_rmse"], rel=1e-9)
        # Behind the recorded leader, the clone's mean speed is the recorded driver's within a few
        # per cent (free driving in car_following showed +191 %).
        assert abs(rows[driver]["avg speed err (%)"]) < 15
    assert {r[1] for r in per_driver["rows"]} == {"Style BC", "BC"}
    assert (page.parent / "fig_reproduction_replay.png").is_file()
    assert [s["id"] for s in report["sections"]] == ["data", "reproduction", "embedding", "provenance"]


def test_the_page_is_rendered_from_report_json_alone(full):
    """The page module renders; it neither simulates nor trains (report.data does)."""
    import subprocess
    import sys

    page, report = full
    code = ("import json, sys; from driverstyle.report.page import render_html; "
            f"html = render_html(json.load(open({str(page.parent / 'report.json')!r}, encoding='utf-8'))); "
            f"assert html == open({str(page)!r}, encoding='utf-8').read(); "
            "heavy = [m for m in sys.modules if m.split('.')[0] in ('libsumo', 'torch', 'matplotlib') "
            "or m.startswith(('driverstyle.sim', 'driverstyle.drive', 'driverstyle.learn'))]; "
            "assert not heavy, heavy")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-1500:]


# --------------------------------------------------------------------------------------------
# In a real browser (headless Chromium; required in CI)
# --------------------------------------------------------------------------------------------


def _browser_check():
    """tests/check_report_browser.py as a module, and the browser it will drive (skip or fail without one)."""
    import importlib.util
    import os
    import sys

    module = sys.modules.get("check_report_browser")
    if module is None:
        spec = importlib.util.spec_from_file_location("check_report_browser", Path(__file__).with_name("check_report_browser.py"))
        module = sys.modules["check_report_browser"] = importlib.util.module_from_spec(spec)  # dataclasses look it up
        spec.loader.exec_module(module)
    browser = module.find_browser()
    if browser is None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"CI=true but {module.INSTALL_HINT}")
        pytest.skip(module.INSTALL_HINT)
    return module, browser


def test_report_in_headless_chromium(full, tmp_path):
    check, browser = _browser_check()
    page, report = full
    seen = check.check_page(page, browser=browser, screenshot=tmp_path / "shot.png")
    assert seen.errors == []
    figures = [b["file"] for s in report["sections"] for b in s["blocks"] if b["type"] == "figure"]
    assert [i["src"] for i in seen.images] == figures and seen.unloaded == []
    assert all(i["naturalWidth"] >= 600 for i in seen.images)
    assert seen.sections == [s["id"] for s in report["sections"]]
    assert seen.sections == ["data", "reproduction", "timeseries", "embedding", "calibration", "crosscheck", "provenance"]
    assert seen.title == report["title"] and (tmp_path / "shot.png").read_bytes()[:8] == PNG_MAGIC


def test_the_browser_check_sees_a_missing_figure_and_a_script_error(full, tmp_path):
    import shutil

    check, browser = _browser_check()
    page, _ = full
    broken = tmp_path / "report"
    shutil.copytree(page.parent, broken)
    (broken / "fig_embedding.png").unlink()
    html = (broken / "index.html").read_text(encoding="utf-8")
    (broken / "index.html").write_text(html.replace("</body>", "<script>console.error('boom'); notDefined();</script></body>"), encoding="utf-8")
    seen = check.check_page(broken / "index.html", browser=browser)
    assert seen.unloaded == ["fig_embedding.png"]
    assert any("boom" in e for e in seen.errors) and any("notDefined" in e for e in seen.errors)
    assert any("fig_embedding.png" in e for e in seen.errors)
