"""A recording seen as a person sees it, without a display: rerun's own web viewer served on
127.0.0.1, opened in headless Chromium (software WebGL, SwiftShader) and photographed.

`served(paths)` runs `rerun --web-viewer` on two free loopback ports (its web and gRPC
servers bind 0.0.0.0 unless told) and yields the page's address; `photograph(url, out)`
starts Chromium itself, drives it through Playwright over the DevTools protocol (so no
browser is ever downloaded) and waits until the viewer has drawn and settled. Both
processes are started in sessions of their own and stopped by their process ids.

Why the polling: the viewer is a WebAssembly program that takes 30-60 s to start on a
2-core machine with no GPU; a fixed sleep is either too short under load or wastes time.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
import urllib.parse
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from flight.interrupt import deferred
from flight.output.durable import can_write_file, write_atomic
from flight.output.recorder import viewer_executable

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")
# Headless, as root (no sandbox), WebGL on SwiftShader; nothing that phones home (this
# machine's network refuses it, and a viewer of local files has no business there).
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--use-angle=swiftshader",
                  "--enable-unsafe-swiftshader", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update",
                  "--disable-sync", "--hide-scrollbars", "--mute-audio")
VIEWPORT = (1600, 1000)  # CSS pixels: the README's pictures and the browser test's layout
START_TIMEOUT_S = 30.0  # for rerun's servers to listen (they do in about a second)
DRAW_TIMEOUT_S = 300.0  # for the viewer to draw: 30-60 s here, more on a loaded machine
POLL_S = 2.0  # between two pictures while waiting
SETTLED = 2  # identical pictures in a row that mean the viewer is done drawing
CANVAS_ID = "the_canvas_id"  # the element rerun's page draws the viewer in
GROUP_GONE_S = 10.0  # for a SIGKILLed process group to be gone (milliseconds; a guard)


class ViewerError(OSError):
    """The web viewer or the browser could not start or did not draw in time (one line)."""


def chromium_executable() -> Path | None:
    """Debian's /usr/bin/chromium (or another Chromium on PATH); None if there is none."""
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return Path(found)
    return None


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _stop(proc: subprocess.Popen) -> None:
    """Stop a process started with start_new_session=True, then whatever it started and
    left behind, by its process group (whose id is its pid). The leader goes first, with
    SIGTERM, so that it can reap its own children (Chromium's dozen helpers): killed at once,
    they would be orphans, and where nothing reaps orphans they stay as zombies."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    # A SIGKILLed process is not gone when kill() returns (a loaded machine left one of
    # Chromium's helpers running past the return): wait until the group is, so a caller
    # finds nothing of the browser left. SIGKILL cannot be refused; the bound is a guard.
    deadline = time.monotonic() + GROUP_GONE_S
    while _group_alive(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.02)


def _group_alive(pgid: int) -> bool:
    """Whether a live (not zombie) process of process group `pgid` remains (/proc)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):  # it ended while we looked
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            return True
    return False


def _rerun_binary() -> Path | None:
    """rerun-sdk's viewer binary itself, not the `rerun` script that runs it as a child (a
    grandchild could not be reaped here); else whatever `rerun` there is."""
    try:
        import rerun_cli
    except ImportError:
        return viewer_executable()
    binary = Path(rerun_cli.__file__).parent / "rerun"
    return binary if binary.is_file() else viewer_executable()


def _last_line(path: Path) -> str:
    lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    return lines[-1].strip() if lines else "no output"


@contextlib.contextmanager
def served(paths: list[Path], pids: list[int] | None = None) -> Iterator[str]:
    """Serve recordings with rerun's web viewer on 127.0.0.1; yields the page's URL (WebGL
    renderer, loading the recordings from the gRPC server). `pids`, if given, receives the
    server's process id (tests check it is gone afterwards)."""
    rerun = _rerun_binary()
    if rerun is None:
        raise ViewerError("no rerun viewer beside this Python or on PATH (pip install "
                          "rerun-sdk installs it)")
    web, grpc = _free_port(), _free_port()
    # BROWSER=true: rerun opens the page in the system's browser unless told otherwise.
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.update(BROWSER="true", RERUN_ANALYTICS="false")
    with tempfile.TemporaryDirectory(prefix="bopomdp-viewer-") as tmp:
        log = Path(tmp) / "rerun.log"
        proc = None
        try:
            with open(log, "wb") as fh, deferred():  # a signal meanwhile: after `proc =`
                proc = subprocess.Popen(
                    [str(rerun), "--web-viewer", "--renderer", "webgl", "--bind", "127.0.0.1",
                     "--port", str(grpc), "--web-viewer-port", str(web),
                     "--hide-welcome-screen", *map(str, paths)],
                    stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT, env=env,
                    start_new_session=True)
                if pids is not None:
                    pids.append(proc.pid)
            deadline = time.monotonic() + START_TIMEOUT_S
            while not (_listening(web) and _listening(grpc)):
                if proc.poll() is not None:
                    raise ViewerError(f"rerun's web viewer exited: {_last_line(log)}")
                if time.monotonic() > deadline:
                    raise ViewerError(f"rerun's web viewer did not listen within "
                                      f"{START_TIMEOUT_S:.0f} s: {_last_line(log)}")
                time.sleep(0.1)
            source = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
            yield f"http://127.0.0.1:{web}/?url={source}&renderer=webgl"
        finally:
            if proc is not None:
                _stop(proc)


def _devtools_port(profile: Path, proc: subprocess.Popen, deadline: float) -> int:
    """The port Chromium chose for --remote-debugging-port=0 (it writes it in the profile)."""
    marker = profile / "DevToolsActivePort"
    while True:
        if marker.is_file():
            first = marker.read_text().split("\n", 1)[0].strip()
            if first.isdigit():
                return int(first)
        if proc.poll() is not None:
            raise ViewerError(f"chromium exited with status {proc.returncode} before it "
                              f"opened its DevTools port")
        if time.monotonic() > deadline:
            raise ViewerError("chromium did not open its DevTools port in time")
        time.sleep(0.1)


def decode_png(data: bytes) -> np.ndarray:
    """PNG bytes -> RGB uint8 array (rows, columns, 3)."""
    import matplotlib.image as mpimg

    rgb = mpimg.imread(io.BytesIO(data), format="png")[..., :3]
    return np.round(rgb * 255).astype(np.uint8)


def _browser():
    """(sync_playwright, Playwright's Error, the Chromium binary), or ViewerError saying what
    is missing."""
    try:
        from playwright.sync_api import Error, sync_playwright
    except ImportError:
        raise ViewerError("a screenshot needs Playwright (pip install playwright; it "
                          "drives the system's Chromium, no browser download)") from None
    chromium = chromium_executable()
    if chromium is None:
        raise ViewerError("a screenshot needs Chromium (/usr/bin/chromium: apt-get install "
                          "chromium)")
    return sync_playwright, Error, chromium


def photograph(url: str, out: Path, viewport: tuple[int, int] = VIEWPORT,
               timeout_s: float = DRAW_TIMEOUT_S, pids: list[int] | None = None) -> np.ndarray:
    """Open `url` in headless Chromium and write a PNG of the page to `out` once the viewer
    has drawn (the page is no longer one colour) and settled (SETTLED identical pictures
    POLL_S apart); returns the picture as RGB (rows, columns, 3). `pids` receives the
    browser's process id. Raises ViewerError, one line, if it does not happen in time."""
    sync_playwright, PlaywrightError, chromium = _browser()
    deadline = time.monotonic() + timeout_s
    with tempfile.TemporaryDirectory(prefix="bopomdp-chromium-") as profile:
        proc = None
        try:
            with deferred():  # a signal meanwhile comes after `proc =` (see served)
                proc = subprocess.Popen(
                    [str(chromium), *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
                     "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0",
                     f"--window-size={viewport[0]},{viewport[1]}", "about:blank"],
                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL, start_new_session=True)
                if pids is not None:
                    pids.append(proc.pid)
            port = _devtools_port(Path(profile), proc, deadline)
            with playwright_started(sync_playwright) as pw:
                browser = pw.chromium.connect_over_cdp(f"http://127.0.0.1:{port}")
                try:
                    page = browser.contexts[0].new_page()
                    page.set_viewport_size({"width": viewport[0], "height": viewport[1]})
                    page.goto(url)
                    return _wait_until_drawn(page, out, deadline)
                except PlaywrightError as exc:
                    raise ViewerError(f"chromium: {str(exc).splitlines()[0]}") from None
                finally:
                    browser.close()
        finally:
            if proc is not None:
                _stop(proc)


@contextlib.contextmanager
def playwright_started(sync_playwright) -> Iterator:
    """`with sync_playwright() as pw`, its driver (a Node.js process) started with the stop
    signals deferred: one that lands while the driver starts comes once its stop is
    registered, so the driver is stopped with the rest (a Ctrl-C or SIGTERM inside the
    plain `with`'s start left it running)."""
    with contextlib.ExitStack() as stack:
        with deferred():
            pw = stack.enter_context(sync_playwright())
        yield pw


def _wait_until_drawn(page, out: Path, deadline: float) -> np.ndarray:
    """Poll the page until rerun's canvas is shown (the page shows it once the WebAssembly
    app has started; a loading logo before) and not one colour, then until SETTLED pictures
    in a row are identical (the recording streamed in, the views laid out, the notices
    faded); write the last one to `out` and return it."""
    canvas = page.locator(f"#{CANVAS_ID}")
    previous, same = None, 0
    while True:
        # The page answers slowly while the WebAssembly starts: give it all the time left.
        timeout_ms = max(deadline - time.monotonic(), 1.0) * 1000.0
        png = page.screenshot(timeout=timeout_ms)
        picture = decode_png(png)
        drawn = canvas.is_visible() and int(np.ptp(picture.reshape(-1, 3), axis=0).max()) > 0
        if drawn and previous is not None and np.array_equal(picture, previous):
            same += 1
            if same >= SETTLED - 1:
                write_atomic(out, png)
                return picture
        else:
            same = 0
        previous = picture if drawn else None
        if time.monotonic() > deadline:
            raise ViewerError("the rerun web viewer did not finish drawing in time")
        time.sleep(POLL_S)


def screenshot(paths: list[Path], out: Path) -> np.ndarray:
    """Serve recordings and photograph them (`bopomdp view RUN --screenshot OUT`); returns
    the picture as RGB. Refuses an unwritable `out`, or a missing browser, before the minute
    the viewer takes."""
    out = Path(out)
    if not can_write_file(out):
        raise ViewerError(f"cannot write the screenshot to {out}: "
                          f"{'a folder' if out.is_dir() else 'no writable folder'} there")
    _browser()
    with served(paths) as url:
        return photograph(url, out)
