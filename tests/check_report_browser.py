"""Open a driverstyle report in headless Chromium: screenshot it and fail on console errors.

Not a pytest test (it needs a browser). Usage::

    python tests/check_report_browser.py REPORT_DIR/index.html [--screenshot shot.png]

Without an index.html argument it first builds a tiny report (a few seconds of SUMO). Needs the
``chromium`` binary (Debian: ``apt-get install -y chromium``). Exit 0: page loaded, no console
errors and no failed resource loads; 1 otherwise; 2 when no browser is found.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "chrome")
# Lines of Chromium's stderr log that are the page's fault, not the headless machine's.
PAGE_ERROR = re.compile(r"CONSOLE[(:]\d+|Uncaught|Failed to load resource|net::ERR_FILE_NOT_FOUND|Not allowed to load local resource", re.I)


def tiny_report(folder: Path) -> Path:
    """Build a report from 1 driver per style × 2 episodes × 6 s and 3 training epochs."""
    from driverstyle.calibrate import calibrate, write_profiles
    from driverstyle.crosscheck import crosscheck, write_crosscheck
    from driverstyle.generate import generate_to_file
    from driverstyle.learn.model import TrainConfig, save
    from driverstyle.learn.train import train
    from driverstyle.report import build_report

    result = generate_to_file(folder / "demos.parquet", drivers_per_style=1, episodes=2, duration=6.0, seed=0, progress=False)
    model = train(result.table, config=TrainConfig(epochs=3), progress=False)
    save(model, folder / "model.pt")
    write_profiles(calibrate(result.table, workers=1, maxiter=3, popsize=4, progress=False), folder / "profiles.xml")
    write_crosscheck(*crosscheck(model, episodes=1, duration=6.0, progress=False), folder / "crosscheck")
    return build_report(demos=folder / "demos.parquet", model=folder / "model.pt", profiles=folder / "profiles.json",
                        crosscheck=folder / "crosscheck", out=folder / "report", rollout_episodes=1)


def check(page: Path, screenshot: Path) -> int:
    """Load ``page``, save ``screenshot``; return the number of console/resource errors."""
    browser = next((b for b in map(shutil.which, BROWSERS) if b), None)
    if browser is None:
        print("no Chromium found (apt-get install -y chromium)", file=sys.stderr)
        sys.exit(2)
    with tempfile.TemporaryDirectory(prefix="chromium-profile-") as profile:
        cmd = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
               "--enable-logging=stderr", "--v=0", f"--screenshot={screenshot}", "--window-size=1280,2400",
               page.resolve().as_uri()]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    errors = [line for line in proc.stderr.splitlines() if PAGE_ERROR.search(line)]
    # file:// pages log no failed image loads: check every <img src> exists beside the page.
    for src in re.findall(r'<img[^>]*\bsrc="([^"]+)"', page.read_text(encoding="utf-8")):
        if not src.startswith("data:") and not (page.parent / src).is_file():
            errors.append(f"missing image {src}")
    for line in errors:
        print(f"page error: {line}")
    if proc.returncode != 0 or not screenshot.is_file():
        print(f"chromium exited {proc.returncode}; stderr tail:\n" + "\n".join(proc.stderr.splitlines()[-10:]))
        return len(errors) + 1
    print(f"screenshot: {screenshot} ({screenshot.stat().st_size} bytes); console errors: {len(errors)}")
    return len(errors)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("page", nargs="?", type=Path, help="index.html of a report (default: build a tiny one)")
    parser.add_argument("--screenshot", type=Path, default=None, help="PNG to write (default: beside the page)")
    args = parser.parse_args()
    page = args.page
    if page is None:
        page = tiny_report(Path(tempfile.mkdtemp(prefix="driverstyle-report-")))
    if not page.is_file():
        print(f"{page}: no such file", file=sys.stderr)
        return 2
    screenshot = args.screenshot or page.with_name("screenshot.png")
    return 1 if check(page, screenshot) else 0


if __name__ == "__main__":
    sys.exit(main())
