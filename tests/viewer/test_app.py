"""The viewer's controls on a real viser server (no browser): what each one redraws."""

from __future__ import annotations

import contextlib
import io
import time
from types import SimpleNamespace

import pytest

from rfmpose.viewer.app import ViewerApp
from rfmpose.viewer.runs import load_run
from viewer_helpers import K


@pytest.fixture(scope="module")
def viser_server():
    import viser

    with contextlib.redirect_stdout(io.StringIO()):
        srv = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield srv
    with contextlib.redirect_stdout(io.StringIO()):
        srv.stop()


@pytest.fixture()
def server(viser_server):
    """The module's server, emptied for each test."""
    viser_server.gui.reset()
    viser_server.scene.reset()
    return viser_server


def _objects(app):
    return sorted({int(name.split("/")[2]) for name in app.expected_nodes() if name.startswith("/objects/")})


def test_picking_an_object_shows_its_frame_and_candidates(eval_run, server):
    view = load_run(eval_run)
    app = ViewerApp(view, server, object_index=0)
    first = [o.index for o in view.frames[0].objects]
    assert _objects(app) == first and app.selected.index == 0
    assert sum(n.startswith("/candidates/triad_") for n in app.expected_nodes()) == K
    other = view.frames[1].objects[0]
    label = next(k for k, o in app.options.items() if o is other)
    app._on_pick(label)
    assert app.frame_index == 1 and app.selected is other
    assert _objects(app) == [o.index for o in view.frames[1].objects]
    assert int(app.frame_slider.value) == 1
    assert app.mode_image.visible and app.mode_image.image.shape[2] == 3


def test_the_failure_thresholds_reorder_the_list(eval_run, server):
    view = load_run(eval_run)
    app = ViewerApp(view, server)
    errors = [max(o.rot_err / 10.0, o.trans_err / 5.0) for o in app.options.values()]
    failing = [e for e in errors if e > 1]
    assert errors[:len(failing)] == sorted(failing, reverse=True)  # failures first, worst first
    app.list_mode.value = "failures only"  # as the browser sets it: the callback runs
    app.rot_threshold.value = 1000.0
    app.trans_threshold.value = 1000.0
    assert app.max_rot_err == 1000.0 and list(app.object_list.options) == ["(no failures)"]


def test_ranking_by_translation_redraws_the_candidates(eval_run, server):
    app = ViewerApp(load_run(eval_run), server, object_index=0)
    app._on_rank("translation")
    assert app.rank_by == "translation" and "/candidates/aggregate" in app.expected_nodes()


def test_the_frame_slider_and_play_step_through_a_track(track_run, server):
    view = load_run(track_run)
    app = ViewerApp(view, server, frame=0)
    app.frame_slider.value = 3
    assert app.frame_index == 3 and any(n.startswith("/tracks/") for n in app.expected_nodes())
    assert "frame **4 / 6**" in app.running_text.content
    app.fps.value = 30.0
    app._toggle_play()
    deadline = time.monotonic() + 20
    while app.frame_index == 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    app._toggle_play()
    assert app.frame_index != 3 and app.play_button.label == "play"


def test_the_camera_buttons_frame_the_object_or_the_frame(eval_run, server):
    app = ViewerApp(load_run(eval_run), server, object_index=0)
    whole, _ = app.camera_pose()
    app._on_look(SimpleNamespace(target=SimpleNamespace(value="selected object"), client=None))
    close, _ = app.camera_pose()
    centre = app.selected.cloud.mean(0)
    assert app.look == "object"
    assert ((close - centre) ** 2).sum() < ((whole - centre) ** 2).sum()
