"""The runnable examples in demos/ run at tiny sizes."""

import subprocess
import sys
from pathlib import Path

DEMOS = Path(__file__).resolve().parents[1] / "demos"


def run(script: str, *args: str) -> str:
    done = subprocess.run([sys.executable, str(DEMOS / script), *args], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_three_styles(tmp_path):
    out = run("three_styles.py", "--out", str(tmp_path), "--tiny")
    assert "keep_speed" in out and (tmp_path / "report" / "index.html").is_file()


def test_custom_style(tmp_path):
    out = run("custom_style.py", "--out", str(tmp_path), "--tiny")
    assert "timid_00" in out and (tmp_path / "model.pt").is_file()


def test_ngsim_profiles_from_a_clone_without_options(tmp_path):
    # No --ngsim and no --out: the repository's own data/ extract, into ./ngsim-out. --drivers
    # only keeps the test short.
    done = subprocess.run([sys.executable, str(DEMOS / "ngsim_profiles.py"), "--drivers", "2"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "Inserted: 40" in done.stdout and (tmp_path / "ngsim-out" / "profiles.xml").is_file()
    assert "i80-0400-0415:" in done.stdout


def test_no_test_or_demo_reads_data_from_outside_the_repository():
    """Tests and demos run from a clone: none may reach for data in a folder beside the repository."""
    root = Path(__file__).resolve().parents[1]
    offenders = [f"{p.relative_to(root)}:{i}" for folder in ("tests", "demos") for p in sorted((root / folder).rglob("*.py"))
                 for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
                 if ("shared/" + "data") in line or ("/work/" + "shared") in line or ("../" + "shared") in line or ("parents[" + "2]") in line]
    assert not offenders, offenders
