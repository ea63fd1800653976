"""A run folder from someone else cannot put markup into the viewer's page, and a foreign page
cannot open the viewer's WebSocket."""

from __future__ import annotations

import json
import shutil

import pytest

from rfmpose.viewer.app import legend_html, object_text, panel_markdown
from rfmpose.viewer.runs import load_run
from rfmpose.viewer.safety import markdown_text, origin_refusal

PAYLOADS = ["<img src=x onerror=alert(1)>", "<iframe srcdoc='<script>alert(1)</script>'>",
            "[click](javascript:alert(1))", "![x](http://evil.example/x.png)"]


@pytest.mark.parametrize("payload", PAYLOADS)
def test_markdown_text_leaves_no_markup(payload):
    text = markdown_text(payload)
    assert "<" not in text and ">" not in text
    assert "](" not in text.replace("\\](", "").replace("\\]\\(", "")  # no link or image syntax left


def test_strings_of_a_hostile_eval_run_reach_the_panel_as_text(eval_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(eval_run, run)
    metrics = json.loads((run / "metrics.json").read_text())
    metrics["method"] = PAYLOADS[0]
    metrics.setdefault("accuracy", {}).setdefault("mean", {})["5deg2cm"] = PAYLOADS[1]  # not a number
    (run / "metrics.json").write_text(json.dumps(metrics))
    lines = (run / "predictions.jsonl").read_text().splitlines()
    first = json.loads(lines[0])
    first["category"] = PAYLOADS[1]
    (run / "predictions.jsonl").write_text("\n".join([json.dumps(first), *lines[1:]]) + "\n")
    view = load_run(run)
    view.notes.append(PAYLOADS[2])
    view.score_kind = PAYLOADS[0]
    panel = panel_markdown(view)
    assert "<img" not in panel and "<iframe" not in panel and "](javascript" not in panel
    assert "&lt;img src=x onerror=alert\\(1\\)&gt;" in panel  # shown, as text
    assert "<img" not in legend_html(view)
    hostile = next(o for f in view.frames for o in f.objects if o.category == PAYLOADS[1])
    assert "<iframe" not in object_text(hostile, 10.0, 5.0)


def test_only_the_pages_own_origin_on_a_local_host_may_connect():
    hosts = frozenset({"localhost", "127.0.0.1"})
    assert origin_refusal({"Host": "127.0.0.1:8080", "Origin": "http://127.0.0.1:8080"}, hosts) is None
    assert origin_refusal({"Host": "localhost:8080"}, hosts) is None  # not a browser: no Origin
    assert "origin 'http://evil.example'" in origin_refusal({"Host": "127.0.0.1:8080",
                                                             "Origin": "http://evil.example"}, hosts)
    # DNS rebinding: a foreign name resolving to this machine, page and socket on that name
    assert "host 'evil.example:8080'" in origin_refusal({"Host": "evil.example:8080",
                                                         "Origin": "http://evil.example:8080"}, hosts)


def test_the_viewer_server_refuses_a_foreign_origin_and_serves_its_own():
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    import viser

    from rfmpose.viewer.command import _start_server, _stop

    server = _start_server(viser, "127.0.0.1", 0)
    try:
        port = server.get_port()
        url, own = f"ws://127.0.0.1:{port}", f"http://127.0.0.1:{port}"
        with pytest.raises(InvalidStatus) as refused:
            connect(url, origin="http://evil.example", subprotocols=["viser-v1"], open_timeout=10)
        assert refused.value.response.status_code == 403
        with connect(url, origin=own, subprotocols=[f"viser-{viser.__version__}"], open_timeout=10) as ws:
            assert ws.protocol is not None
    finally:
        _stop(server)
