"""Open a driverstyle report in headless Chromium and check what a reader would see.

Used by ``tests/test_report.py::test_report_in_headless_chromium`` and runnable on its own::

    python tests/check_report_browser.py REPORT_DIR/index.html [--screenshot shot.png]

Chromium is driven through the DevTools protocol over a pipe (``--remote-debugging-pipe``: no
port, no extra Python package). After the page's load event, :func:`check_page` returns the
console errors, uncaught exceptions and failed loads the browser logged, every ``<img>`` with its
natural width (0: not loaded), and the ids of the page's sections. Needs the ``chromium`` binary
(Debian: ``apt-get install -y chromium``). Exit 0: no errors, every image loaded; 1 otherwise;
2 when no browser is found.
"""

from __future__ import annotations

import argparse
import base64
import fcntl
import json
import os
import select
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "chrome")
INSTALL_HINT = "no Chromium found: install it with `apt-get install -y chromium` (Debian) to run the browser test"
TIMEOUT = 60.0  # s, for the whole page check
#: Evaluated in the page after its load event.
_INSPECT = """JSON.stringify({
  images: Array.from(document.images).map(i => ({src: i.getAttribute('src'), complete: i.complete, naturalWidth: i.naturalWidth})),
  sections: Array.from(document.querySelectorAll('section[id]')).map(s => s.id),
  title: document.title
})"""


def find_browser() -> str | None:
    """The path of a Chromium-family browser on PATH, or None."""
    return next((b for b in map(shutil.which, BROWSERS) if b), None)


@dataclass
class PageCheck:
    """What the browser saw: errors it logged, the images and the section ids of the page."""

    errors: list[str] = field(default_factory=list)
    images: list[dict] = field(default_factory=list)
    sections: list[str] = field(default_factory=list)
    title: str = ""

    @property
    def unloaded(self) -> list[str]:
        """The ``src`` of every image the browser could not display (natural width 0)."""
        return [i["src"] for i in self.images if not i["complete"] or i["naturalWidth"] <= 0]


class _Pipe:
    """The DevTools protocol over Chromium's pipe: JSON messages ending in a NUL byte."""

    def __init__(self, write_fd: int, read_fd: int, deadline: float):
        self.write_fd, self.read_fd, self.deadline = write_fd, read_fd, deadline
        self.buffer = b""
        self.next_id = 0
        self.events: list[dict] = []

    def send(self, method: str, params: dict | None = None, session: str | None = None) -> dict:
        """Send one command and return its result (events that arrive meanwhile are kept)."""
        self.next_id += 1
        message = {"id": self.next_id, "method": method, "params": params or {}}
        if session:
            message["sessionId"] = session
        os.write(self.write_fd, json.dumps(message).encode() + b"\0")
        while True:
            reply = self._receive()
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error'].get('message')}")
                return reply.get("result", {})
            self.events.append(reply)

    def wait_for(self, method: str) -> dict:
        """The first event ``method`` (already received or still to come)."""
        while True:
            for event in self.events:
                if event.get("method") == method:
                    return event
            self.events.append(self._receive())

    def _receive(self) -> dict:
        while b"\0" not in self.buffer:
            left = self.deadline - time.monotonic()
            if left <= 0 or not select.select([self.read_fd], [], [], left)[0]:
                raise TimeoutError("Chromium did not answer in time")
            chunk = os.read(self.read_fd, 1 << 16)
            if not chunk:
                raise RuntimeError("Chromium closed the DevTools pipe (it exited?)")
            self.buffer += chunk
        message, self.buffer = self.buffer.split(b"\0", 1)
        return json.loads(message)


def _errors(events: list[dict]) -> list[str]:
    """Console errors, uncaught exceptions and failed loads among the protocol's events."""
    found = []
    for event in events:
        method, params = event.get("method"), event.get("params", {})
        if method == "Runtime.exceptionThrown":
            details = params.get("exceptionDetails", {})
            found.append(f"uncaught: {details.get('exception', {}).get('description') or details.get('text')}")
        elif method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            found.append("console.error: " + " ".join(str(a.get("value", a.get("description", ""))) for a in params.get("args", [])))
        elif method == "Log.entryAdded" and params.get("entry", {}).get("level") == "error":
            entry = params["entry"]
            found.append(f"{entry.get('source')}: {entry.get('text')} {entry.get('url', '')}".strip())
        elif method == "Network.loadingFailed":
            found.append(f"failed load: {params.get('errorText')}")
    return found


def _above_4(fd: int) -> int:
    """``fd`` moved to a number above 4, so that making the child's ends its fds 3 and 4 cannot
    overwrite one with the other (pytest's capture may hold low numbers)."""
    high = fcntl.fcntl(fd, fcntl.F_DUPFD, 10)
    os.close(fd)
    return high


def check_page(page: Path, *, browser: str | None = None, screenshot: Path | None = None) -> PageCheck:
    """Load ``page`` in headless Chromium and report what it saw (see :class:`PageCheck`)."""
    browser = browser or find_browser()
    if browser is None:
        raise FileNotFoundError(INSTALL_HINT)
    to_browser_r, to_browser_w = os.pipe()
    from_browser_r, from_browser_w = os.pipe()
    to_browser_r, from_browser_w = _above_4(to_browser_r), _above_4(from_browser_w)
    with tempfile.TemporaryDirectory(prefix="chromium-profile-") as profile, open(Path(profile) / "stderr.log", "w+") as log:
        args = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                "--disable-sync", "--no-first-run", "--no-default-browser-check", f"--user-data-dir={profile}/data",
                "--remote-debugging-pipe", "--window-size=1280,2400", "about:blank"]
        # Chromium reads the protocol from fd 3 and writes it to fd 4 (bash: dash takes one-digit fds only).
        proc = subprocess.Popen(["bash", "-c", f'exec "$0" "$@" 3<&{to_browser_r} 4>&{from_browser_w}', browser, *args],
                                pass_fds=(to_browser_r, from_browser_w), stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=log)
        os.close(to_browser_r)
        os.close(from_browser_w)
        pipe = _Pipe(to_browser_w, from_browser_r, time.monotonic() + TIMEOUT)
        try:
            target = pipe.send("Target.createTarget", {"url": "about:blank"})["targetId"]
            session = pipe.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
            for domain in ("Page", "Runtime", "Log", "Network"):
                pipe.send(f"{domain}.enable", session=session)
            pipe.send("Page.navigate", {"url": page.resolve().as_uri()}, session=session)
            pipe.wait_for("Page.loadEventFired")
            value = pipe.send("Runtime.evaluate", {"expression": _INSPECT, "returnByValue": True}, session=session)
            seen = json.loads(value["result"]["value"])
            if screenshot is not None:
                shot = pipe.send("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True}, session=session)
                screenshot.write_bytes(base64.b64decode(shot["data"]))
            try:
                pipe.send("Browser.close")
            except RuntimeError:
                pass  # the pipe closes as the browser exits
        except (RuntimeError, TimeoutError) as exc:
            log.seek(0)
            tail = "\n".join(log.read().splitlines()[-8:])
            raise RuntimeError(f"{exc}; {browser} {' '.join(args)}; its stderr ends:\n{tail}") from None
        finally:
            os.close(to_browser_w)
            os.close(from_browser_r)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    return PageCheck(errors=_errors(pipe.events), images=seen["images"], sections=seen["sections"], title=seen["title"])


def tiny_report(folder: Path) -> Path:
    """Build a report with every section: 1 driver per style × 2 episodes × 6 s, 3 epochs."""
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("page", nargs="?", type=Path, help="index.html of a report (default: build a tiny one)")
    parser.add_argument("--screenshot", type=Path, default=None, help="PNG to write (default: beside the page)")
    args = parser.parse_args()
    if find_browser() is None:
        print(INSTALL_HINT, file=sys.stderr)
        return 2
    page = args.page or tiny_report(Path(tempfile.mkdtemp(prefix="driverstyle-report-")))
    if not page.is_file():
        print(f"{page}: no such file", file=sys.stderr)
        return 2
    screenshot = args.screenshot or page.with_name("screenshot.png")
    seen = check_page(page, screenshot=screenshot)
    for line in seen.errors:
        print(f"page error: {line}")
    for src in seen.unloaded:
        print(f"image not loaded: {src}")
    print(f"sections: {', '.join(seen.sections)}; images: {len(seen.images)}; screenshot: {screenshot}")
    return 1 if seen.errors or seen.unloaded else 0


if __name__ == "__main__":
    sys.exit(main())
