"""Serve a recording with Rerun's web viewer, open it in headless Chromium, take screenshots.

Shared by the browser test (``tests/simloop/test_browser.py``) and ``make screenshot``::

    python -m tests.simloop.browser RECORDING.rrd OUT.png

The gRPC server's, the web viewer's and Chromium's DevTools ports are picked free at run
time, so runs never collide, and every process started here is ended (its whole process
group) on the way out, even on failure; Linux also ends them if this process dies first.

Chromium renders WebGL in software (SwiftShader) and the viewer ingests the served recording
a little per frame, so a full-size viewer takes minutes to take in a recording of a few
hundred ticks on a small CPU. ``capture`` therefore loads it in a tiny viewport first (Rerun
collapses its panels there and every frame is cheap), then restores ``WINDOW`` and polls
full-size screenshots until a check passes. Restoring re-opens the panels a little
differently from a viewer that never shrank (a taller time panel, an expanded blueprint
tree), hence the margins of ``MAP_REGION``.

The check (``entity_pixels``) counts pixels of the ego's and the predictions' colours
(``simloop.viz.VizStyle``) in the map view: the viewer draws on a canvas, so pixels are what a
test can see.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import ctypes
import importlib.util
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from simloop.viz import VizConfig, VizStyle, viewer_url

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
INSTALL_HINT = "no Chromium found: install it with `apt-get install chromium`"

WINDOW = (1600, 900)
"""The viewport of the screenshots (CSS pixels, device pixel ratio 1)."""

LOADING_WINDOW = (400, 225)
"""The viewport while the recording streams in: small enough that Rerun collapses its side
and time panels."""

MAP_REGION = (0.13, 0.53, 0.07, 0.66)
"""The map view of the default blueprint, as fractions (left, right, top, bottom) of a
``WINDOW`` screenshot: right of the sources and blueprint panel, left of the metric plots,
below the view's tab, above the legend view (which shows every class colour), whether or not
the viewport was restored from ``LOADING_WINDOW``. Measured on Rerun 0.41's web viewer."""

COLOR_TOLERANCE = 12
"""A pixel matches a colour when it is within this (per channel) of a blend of the colour
over the view's background: thin lines are anti-aliased into the background."""

MIN_COVERAGE = 0.5
"""...and at least this much of the blend is the colour (fainter edge pixels do not count)."""

MIN_PIXELS = 60
"""Pixels of each colour the map view must show for ``entities_shown`` (the test's 20 m x 8 m
ego with a 4-s prediction shows about 250 and 350; a view without agents 0)."""


def find_chromium() -> str | None:
    """The path of an installed Chromium (or Chrome), or None."""
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


def rerun_binary() -> str:
    """The viewer binary of the installed rerun-sdk (``rerun_cli/rerun``, which the ``rerun``
    script only wraps), else the ``rerun`` beside this Python or on PATH."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        binary = Path(spec.origin).with_name("rerun")
        if binary.exists():
            return str(binary)
    beside = Path(sys.executable).with_name("rerun")
    found = str(beside) if beside.exists() else shutil.which("rerun")
    if found is None:
        raise RuntimeError("no `rerun` CLI beside this Python or on PATH (pip install rerun-sdk)")
    return found


def free_port() -> int:
    """A TCP port nobody listens on right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def wait_for_port(port: int, process: subprocess.Popen, timeout_s: float) -> None:
    """Return once 127.0.0.1:port accepts a connection; raise if ``process`` exits first."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"{process.args[0]} exited with {process.returncode} early")
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
            probe.settimeout(0.5)
            if probe.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"nothing listens on port {port} after {timeout_s:.0f} s")


def _die_with_parent() -> None:
    """In the child before exec: new session (own process group), and on Linux SIGTERM when
    the parent dies, so a killed test leaves no server or browser behind."""
    os.setsid()
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            pr_set_pdeathsig = 1
            ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)


@contextlib.contextmanager
def started(args: list[str], log: Path) -> Iterator[subprocess.Popen]:
    """Run ``args`` in its own process group (output to ``log``); end the group on exit."""
    with open(log, "wb") as out:
        process = subprocess.Popen(
            args, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            preexec_fn=_die_with_parent,
        )  # fmt: skip
    try:
        yield process
    finally:
        _end_group(process)


def _end_group(process: subprocess.Popen) -> None:
    """SIGTERM the process group of ``process``, SIGKILL it after 5 s, reap the process."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, sig)
        try:
            process.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            continue
        # The leader is gone; whatever it left in its group goes too.
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        return


class DevTools:
    """One DevTools session with the page, open while the viewer is up (Chromium drops a
    session's emulated viewport when the session closes)."""

    def __init__(self, port: int, timeout_s: float = 60.0) -> None:
        import websocket  # websocket-client, a test dependency

        deadline = time.monotonic() + timeout_s
        while True:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=10) as reply:
                pages = [t for t in json.load(reply) if t.get("type") == "page"]
            if pages or time.monotonic() >= deadline:
                break
            time.sleep(0.5)
        if not pages:
            raise RuntimeError(f"no page target on DevTools port {port} after {timeout_s:.0f} s")
        self._socket = websocket.create_connection(
            pages[0]["webSocketDebuggerUrl"], timeout=timeout_s, suppress_origin=True
        )
        self._next_id = 0

    def call(self, method: str, **params: object) -> dict:
        """Send one command and return its result (events that arrive meanwhile are dropped)."""
        self._next_id += 1
        self._socket.send(json.dumps({"id": self._next_id, "method": method, "params": params}))
        while True:
            message = json.loads(self._socket.recv())
            if message.get("id") == self._next_id:
                break
        if "error" in message:
            raise RuntimeError(f"{method}: {message['error']}")
        return message["result"]

    def close(self) -> None:
        self._socket.close()


@dataclass
class Viewer:
    """A served recording open in headless Chromium."""

    url: str
    chromium: subprocess.Popen
    devtools: DevTools

    def set_viewport(self, size: tuple[int, int]) -> None:
        """Emulate a viewport of ``size`` CSS pixels at device pixel ratio 1."""
        self.devtools.call(
            "Emulation.setDeviceMetricsOverride",
            width=size[0], height=size[1], deviceScaleFactor=1, mobile=False,
        )  # fmt: skip

    def screenshot(self) -> bytes:
        """A PNG of the viewport, over the DevTools protocol."""
        if self.chromium.poll() is not None:
            raise RuntimeError(f"chromium exited with {self.chromium.returncode}")
        return base64.b64decode(self.devtools.call("Page.captureScreenshot", format="png")["data"])


@contextlib.contextmanager
def open_viewer(
    recording: Path | None, window: tuple[int, int] = WINDOW, scratch: Path | None = None
) -> Iterator[Viewer]:
    """Serve ``recording`` (None: a viewer with no recording) with ``rerun --serve-web`` on
    free ports and open the web viewer in headless Chromium at a ``window`` viewport; end both
    on exit. Their logs go to ``scratch`` (default: a temporary folder, removed after)."""
    chromium = find_chromium()
    if chromium is None:
        raise RuntimeError(INSTALL_HINT)
    ports: set[int] = set()
    while len(ports) < 3:
        ports.add(free_port())
    grpc_port, web_port, devtools_port = sorted(ports)
    url = viewer_url(VizConfig(mode="serve", grpc_port=grpc_port, web_port=web_port))
    with contextlib.ExitStack() as stack:
        if scratch is None:
            scratch = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="simloop-")))
        scratch.mkdir(parents=True, exist_ok=True)
        serve = [
            rerun_binary(), "--serve-web", "--bind", "127.0.0.1",
            "--port", str(grpc_port), "--web-viewer-port", str(web_port),
            "--hide-welcome-screen",
        ] + ([str(recording)] if recording is not None else [])  # fmt: skip
        server = stack.enter_context(started(serve, scratch / "rerun.log"))
        wait_for_port(web_port, server, timeout_s=60)
        wait_for_port(grpc_port, server, timeout_s=60)
        browser = [
            chromium, "--headless=new", "--no-sandbox", "--use-angle=swiftshader",
            "--use-gl=angle", "--enable-unsafe-swiftshader", "--no-first-run",
            "--no-default-browser-check", "--disable-extensions", "--mute-audio",
            f"--window-size={window[0]},{window[1]}", "--force-device-scale-factor=1",
            f"--user-data-dir={scratch / 'chromium-profile'}",
            f"--remote-debugging-port={devtools_port}", url,
        ]  # fmt: skip
        process = stack.enter_context(started(browser, scratch / "chromium.log"))
        wait_for_port(devtools_port, process, timeout_s=60)
        devtools = DevTools(devtools_port)
        stack.callback(devtools.close)
        viewer = Viewer(url=url, chromium=process, devtools=devtools)
        # The screenshot is the viewport, smaller than --window-size: pin it.
        viewer.set_viewport(window)
        yield viewer


def decode_png(png: bytes) -> np.ndarray:
    """A PNG as uint8 RGB [height, width, 3]."""
    import matplotlib.image

    image = matplotlib.image.imread(io.BytesIO(png), format="png")
    if image.dtype != np.uint8:
        image = np.round(image * 255).astype(np.uint8)
    return image[..., :3]


def region(image: np.ndarray, fractions: tuple[float, float, float, float]) -> np.ndarray:
    """The part of ``image`` within (left, right, top, bottom) fractions of its size."""
    height, width = image.shape[:2]
    left, right, top, bottom = fractions
    rows = slice(round(top * height), round(bottom * height))
    return image[rows, round(left * width) : round(right * width)]


def background(image: np.ndarray) -> np.ndarray:
    """The most common colour of ``image`` (a view's background), as float RGB."""
    packed = image.reshape(-1, 3).astype(np.int64) @ np.array([1 << 16, 1 << 8, 1])
    common = int(np.bincount(packed).argmax())
    return np.array([common >> 16, (common >> 8) & 255, common & 255], dtype=np.float64)


def color_pixels(
    image: np.ndarray,
    color: tuple[int, int, int],
    tolerance: float = COLOR_TOLERANCE,
    min_coverage: float = MIN_COVERAGE,
) -> int:
    """How many pixels of ``image`` show ``color``: within ``tolerance`` of ``color`` blended
    over the image's background with a share of at least ``min_coverage``."""
    pixels = image.astype(np.float64)
    back = background(image)
    step = np.asarray(color, dtype=np.float64) - back
    share = (pixels - back) @ step / (step @ step)
    nearest = back + share[..., None] * step
    close = np.abs(pixels - nearest).max(axis=-1) <= tolerance
    return int((close & (share >= min_coverage) & (share <= 1.2)).sum())


def entity_pixels(png: bytes, style: VizStyle | None = None) -> dict[str, int]:
    """Pixels of the ego's and the predictions' colours in the map view of a screenshot."""
    style = style or VizStyle()
    view = region(decode_png(png), MAP_REGION)
    return {
        "ego": color_pixels(view, style.ego_color),
        "prediction": color_pixels(view, style.prediction_color),
    }


def entities_shown(png: bytes, min_pixels: int = MIN_PIXELS) -> bool:
    """True when the map view shows at least ``min_pixels`` of the ego's and of the
    predictions' colours."""
    return min(entity_pixels(png).values()) >= min_pixels


def load_small(viewer: Viewer, timeout_s: float, every_s: float = 4.0, repeats: int = 3) -> bool:
    """Shrink the viewport to ``LOADING_WINDOW`` until the page has changed and then shown the
    same picture ``repeats`` times in a row (the recording is in), or ``timeout_s`` passes;
    restore ``WINDOW``. Returns whether it settled."""
    viewer.set_viewport(LOADING_WINDOW)
    try:
        deadline = time.monotonic() + timeout_s
        first = previous = decode_png(viewer.screenshot())
        changed, same = False, 0
        while time.monotonic() < deadline:
            time.sleep(every_s)
            image = decode_png(viewer.screenshot())
            changed = changed or not np.array_equal(image, first)
            same = same + 1 if np.array_equal(image, previous) else 0
            previous = image
            if changed and same + 1 >= repeats:
                return True
        return False
    finally:
        viewer.set_viewport(WINDOW)


def shoot_until(
    viewer: Viewer,
    check: Callable[[bytes], bool],
    timeout_s: float = 120.0,
    every_s: float = 4.0,
    steady: bool = False,
) -> tuple[bytes, bool]:
    """Take screenshots every ``every_s`` until ``check`` passes (``steady``: on two shots in
    a row with the same ``entity_pixels``, since the view still zooms while data arrives) or
    ``timeout_s`` passes. Returns the last screenshot and whether the check passed."""
    deadline = time.monotonic() + timeout_s
    previous: dict[str, int] | None = None
    while True:
        png = viewer.screenshot()
        if check(png):
            pixels = entity_pixels(png)
            if not steady or pixels == previous:
                return png, True
            previous = pixels
        else:
            previous = None
        if time.monotonic() >= deadline:
            return png, False
        time.sleep(every_s)


def capture(
    recording: Path,
    check: Callable[[bytes], bool] = entities_shown,
    timeout_s: float = 180.0,
    steady: bool = True,
    scratch: Path | None = None,
) -> tuple[bytes, bool]:
    """Serve ``recording``, load it in a small viewport, then poll ``WINDOW`` screenshots
    until ``check`` passes (``steady``: twice alike); all within about ``timeout_s``. Returns
    the last screenshot and whether the check passed."""
    deadline = time.monotonic() + timeout_s
    with open_viewer(recording, scratch=scratch) as viewer:
        load_small(viewer, timeout_s=0.6 * timeout_s)
        left = max(deadline - time.monotonic(), 10.0)
        return shoot_until(viewer, check, timeout_s=left, steady=steady)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m tests.simloop.browser",
        description="Screenshot a recording in Rerun's web viewer (headless Chromium).",
    )
    parser.add_argument("recording", type=Path, help="the .rrd to show")
    parser.add_argument("out", type=Path, help="where the PNG goes")
    parser.add_argument(
        "--timeout",
        type=float,
        default=900.0,
        help="seconds to wait (900: the demo's 1,500 ticks take about 6 minutes to load)",
    )
    parser.add_argument(
        "--min-pixels",
        type=int,
        default=5,
        help="pixels of the ego's and the predictions' colours the map view must show (5: a "
        "run's cars are small at the view's default zoom)",
    )
    args = parser.parse_args(argv)
    if not args.recording.is_file():
        print(
            f"no recording at {args.recording} (make demo writes runs/demo/recording.rrd)",
            file=sys.stderr,
        )
        return 2
    if find_chromium() is None:
        print(INSTALL_HINT, file=sys.stderr)
        return 2
    started_at = time.monotonic()
    png, shown = capture(
        args.recording, lambda png: entities_shown(png, args.min_pixels), args.timeout
    )
    seconds = time.monotonic() - started_at
    if not shown:
        print(
            f"{args.recording}: the viewer did not show the ego and its predictions steadily "
            f"within --timeout {args.timeout:.0f} s (map view pixels {entity_pixels(png)}); "
            f"{args.out} left as it was",
            file=sys.stderr,
        )
        return 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_bytes(png)
    print(f"wrote {args.out} after {seconds:.0f} s; map view pixels {entity_pixels(png)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
