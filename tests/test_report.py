"""The HTML report: numbers from report.json, valid figures, optional sections, one-line errors."""

import json
import re
from html.parser import HTMLParser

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
