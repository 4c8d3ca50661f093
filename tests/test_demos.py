"""The runnable examples in demos/ run at tiny sizes."""

import subprocess
import sys
from pathlib import Path

import pytest

DEMOS = Path(__file__).resolve().parents[1] / "demos"
SHARED_NGSIM = Path(__file__).resolve().parents[2] / "shared/data/ngsim_i80_0400_0415_pairs.parquet"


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


@pytest.mark.skipif(not SHARED_NGSIM.is_file(), reason="the shared NGSIM extract is not beside the repository")
def test_ngsim_profiles(tmp_path):
    out = run("ngsim_profiles.py", "--out", str(tmp_path), "--drivers", "2")
    assert "Inserted: 40" in out and (tmp_path / "profiles.xml").is_file()
