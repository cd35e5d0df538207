"""The web viewer in a real browser: a short recording served with ``rerun --serve-web`` on free
localhost ports, opened in headless Chromium, must show its agents and predictions.

Slow: about a minute, since Chromium renders WebGL in software (SwiftShader). Skipped only
where no Chromium is installed (``apt-get install chromium``). The pixel check itself is
tested on drawn images first, so a blank viewer, or one that shows only the legend's
colours, is known not to pass it.
"""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from simloop.viz import AgentsFrame, PredictionsFrame, RerunSink, VizConfig, VizStyle
from tests.simloop import browser

needs_chromium = pytest.mark.skipif(browser.find_chromium() is None, reason=browser.INSTALL_HINT)

TICKS = 30
HORIZON = 40
"""Predicted frames (4 s at 10 Hz)."""


def write_recording(out_dir: Path, with_agents: bool = True) -> Path:
    """A 3-s recording: two lane lines, a loss curve and, ``with_agents``, a big ego (20 m x
    8 m, so its outline is easy to find) and another agent driving along them, the ego with a
    prediction. Returns the .rrd."""
    sink = RerunSink(VizConfig(mode="save", out_dir=out_dir))
    lanes = [np.array([[-50.0, y], [50.0, y]]) for y in (-2.0, 5.5)]
    sink.log_map(0, 0.0, "test", lanes)
    past = np.arange(-9, 1, dtype=np.float64)
    ahead = np.arange(1, HORIZON + 1, dtype=np.float64)
    for tick in range(TICKS):
        x = -30.0 + tick
        sink.log_scalars(tick, tick * 0.1, {"loss": 1.0 / (1 + tick)})
        if not with_agents:
            continue
        agents = AgentsFrame(
            track_ids=[1, 2],
            positions=[[x, 0.0], [x + 25.0, 3.5]],
            headings=[0.0, 0.0],
            lengths=[20.0, 20.0],
            widths=[8.0, 8.0],
            is_ego=[True, False],
        )
        history = np.stack(
            [
                np.stack([x + past, np.full_like(past, y)], axis=1)
                for x, y in ((x, 0.0), (x + 25, 3.5))
            ]
        )
        mean = np.stack([x + ahead, 0.05 * ahead], axis=1)[None]
        predictions = PredictionsFrame(
            track_ids=[1],
            mean=mean,
            sigma=np.full((1, HORIZON, 2), 0.5),
            rho=np.zeros((1, HORIZON)),
            cv=np.stack([x + ahead, np.zeros(HORIZON)], axis=1)[None],
        )
        sink.log_tick(tick, tick * 0.1, agents, history, predictions)
    sink.close()
    return out_dir / "recording.rrd"


def png_of(image: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    matplotlib.image.imsave(buffer, image, format="png")
    return buffer.getvalue()


def drawn(boxes: list[tuple[tuple[float, float, float, float], tuple[int, int, int]]]) -> bytes:
    """A white 1600 x 900 screenshot with filled boxes ((left, right, top, bottom) fractions,
    colour)."""
    width, height = browser.WINDOW
    image = np.full((height, width, 3), 255, dtype=np.uint8)
    for (left, right, top, bottom), color in boxes:
        image[
            round(top * height) : round(bottom * height), round(left * width) : round(right * width)
        ] = color
    return png_of(image)


def test_entity_check_on_drawn_screenshots():
    style = VizStyle()
    blank = drawn([])
    assert browser.entity_pixels(blank) == {"ego": 0, "prediction": 0}
    assert not browser.entities_shown(blank)
    # The legend (below the map view, higher once the viewport was restored from the loading
    # size) and the metric plots (right of it) show every colour.
    legend = drawn(
        [((0.2, 0.3, 0.72, 0.8), style.ego_color), ((0.3, 0.4, 0.72, 0.8), style.prediction_color)]
    )
    plots = drawn(
        [((0.6, 0.7, 0.3, 0.4), style.ego_color), ((0.6, 0.7, 0.5, 0.6), style.prediction_color)]
    )
    assert not browser.entities_shown(legend)
    assert not browser.entities_shown(plots)
    ego_only = drawn([((0.2, 0.3, 0.3, 0.31), style.ego_color)])
    assert not browser.entities_shown(ego_only)
    # Half-covered (anti-aliased) pixels of a thin line count.
    faded = tuple(round((c + 255) / 2) for c in style.prediction_color)
    both = drawn([((0.2, 0.3, 0.3, 0.31), style.ego_color), ((0.2, 0.3, 0.5, 0.505), faded)])
    assert browser.entities_shown(both)
    # Neither the agents' nor the map's colour passes for the ego's.
    others = drawn(
        [((0.2, 0.3, 0.3, 0.4), style.agent_color), ((0.2, 0.3, 0.5, 0.6), style.map_color)]
    )
    assert browser.entity_pixels(others) == {"ego": 0, "prediction": 0}


@needs_chromium
def test_web_viewer_shows_the_recordings_entities(tmp_path):
    """Slow (about a minute): serve, open in headless Chromium, poll screenshots."""
    recording = write_recording(tmp_path / "run")
    png, shown = browser.capture(
        recording, browser.entities_shown, timeout_s=150, steady=False, scratch=tmp_path / "logs"
    )
    (tmp_path / "viewer.png").write_bytes(png)
    assert shown, (
        f"the map view never showed the ego and its prediction: pixels {browser.entity_pixels(png)}"
        f" (want >= {browser.MIN_PIXELS} each); last screenshot {tmp_path / 'viewer.png'}, logs "
        f"{tmp_path / 'logs'}"
    )
