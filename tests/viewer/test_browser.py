"""``rfmpose view`` loaded in a real headless Chromium: the scene the browser received holds the
expected clouds, boxes and candidate triads; ``--screenshot`` writes the rendered page.

The counts are read from the page (viser's client keeps the scene tree it received from the
server, ``window.__viserSceneTree``) and compared with what the run's files hold.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from PIL import Image

from rfmpose.viewer.browser import HeadlessBrowser, find_chromium
from viewer_helpers import K, start_view, stop_view, view_output

pytestmark = pytest.mark.skipif(
    find_chromium() is None,
    reason="Chromium is not installed (apt-get install chromium; tools/setup.sh installs it with the dev extra)")


def _count(tree, pattern, kind):
    names = [name for name, message in tree.items() if re.fullmatch(pattern, name)]
    assert all(tree[name] == kind for name in names), {name: tree[name] for name in names}
    return len(names)


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_the_page_of_an_eval_run_shows_its_frame_objects_and_candidates(eval_run):
    records = _lines(eval_run / "predictions.jsonl")
    chosen = 1
    frame = [i for i, r in enumerate(records) if r["frame_id"] == records[chosen]["frame_id"]]
    expected = [r"/frame/cloud", *(rf"/objects/{i}/(cloud|truth|estimate|label)" for i in frame),
                *(rf"/candidates/triad_{k}" for k in range(K))]
    proc, url = start_view(eval_run, "--port", "0", "--object", chosen)
    try:
        with HeadlessBrowser(1200, 800) as browser:
            browser.open(url)
            tree = browser.wait_for_nodes(["/frame/cloud", f"/candidates/triad_{K - 1}", "/candidates/aggregate",
                                           *(f"/objects/{i}/label" for i in frame)])
    finally:
        stop_view(proc)
    assert proc.returncode == 0 and "rfmpose view: stopped" in view_output(proc)  # Ctrl-C stops it cleanly
    assert _count(tree, r"/frame/cloud", "PointCloudMessage") == 1
    assert _count(tree, r"/objects/\d+/cloud", "PointCloudMessage") == len(frame)
    assert _count(tree, r"/objects/\d+/(truth|estimate)", "LineSegmentsMessage") == 2 * len(frame)
    assert _count(tree, r"/objects/\d+/label", "LabelMessage") == len(frame)
    assert _count(tree, r"/candidates/triad_\d+", "LineSegmentsMessage") == K
    assert _count(tree, r"/candidates/aggregate", "LineSegmentsMessage") == 1
    assert {name.split("/")[2] for name in tree if name.startswith("/objects/")} == {str(i) for i in frame}
    assert all(any(re.fullmatch(p, name) for name in tree) for p in expected)


def _pixels_near(image, color, tolerance=60):
    return int((np.abs(image - np.array(color)).sum(-1) < tolerance).sum())


def test_a_screenshot_of_a_track_run_renders_its_frame(track_run, tmp_path, capsys):
    """``--screenshot`` waits until the page's scene tree holds every node the viewer drew (the
    frame, its objects, the trajectories so far), then writes the rendered page."""
    from rfmpose.cli import main
    from rfmpose.viewer.scene import ESTIMATE_COLOR, FAILURE_COLOR, TRUTH_COLOR, object_color

    out = tmp_path / "track.png"
    assert main(["view", str(track_run), "--frame", "4", "--screenshot", str(out), "--size", "640x420",
                 "--points", "8000"]) == 0  # software WebGL draws fewer points faster
    assert f"wrote {out}" in capsys.readouterr().out
    image = np.asarray(Image.open(out).convert("RGB")).astype(int)
    assert image.shape == (420, 640, 3)
    # The true boxes, the estimates and the instances' clouds and paths were drawn.
    assert _pixels_near(image, TRUTH_COLOR) > 30
    assert _pixels_near(image, ESTIMATE_COLOR) + _pixels_near(image, FAILURE_COLOR) > 30
    assert sum(_pixels_near(image, object_color(i)) for i in range(4)) > 100
