"""``rfmpose view PATH`` (or ``rfmpose view --ckpt CKPT --input F``): serve the viewer, print its URL.

PATH is a run folder of ``rfmpose eval`` (run with ``eval.save_candidates=true``) or ``rfmpose
track``, or the JSON of ``rfmpose predict --candidates``. With ``--ckpt`` and an input instead
(``--input``, or ``--depth``/``--mask``/``--intrinsics``, as ``rfmpose predict`` takes them) the
viewer runs the estimate itself, candidates included. ``--screenshot OUT.png`` renders the first
view in headless Chromium and exits instead of serving.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

from rfmpose.errors import UserError
from rfmpose.viewer.loading import RunView
from rfmpose.viewer.runs import load_run

DEFAULT_PORT = 8080
ESTIMATE_FLAGS = ("ckpt", "input", "category", "depth", "mask", "intrinsics", "instance", "ranker")
INSTALL_HINT = "pip install 'rfmpose[viewer]'"


def import_viser() -> Any:
    """The viser module, or a one-line error saying how to install it.

    Raises:
        UserError: viser is not installed.
    """
    try:
        import viser
    except ImportError:
        raise UserError(f"rfmpose view needs viser, an optional extra: {INSTALL_HINT}") from None
    return viser


def check_port(host: str, port: int) -> None:
    """Refuse a port something already listens on (viser would silently take the next one).

    Raises:
        UserError: Naming the port and how to choose another.
    """
    if port == 0:
        return
    if not 0 < port < 65536:
        raise UserError(f"--port {port}: expected a port number in 1..65535 (or 0 for any free port)")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server will bind
        try:
            probe.bind((host, port))
        except OSError as exc:
            raise UserError(f"port {port} on {host} is in use ({exc.strerror or exc}); choose another with "
                            "--port N, or --port 0 for any free port") from None


def parse_size(text: str) -> tuple[int, int]:
    """``1600x1000`` → ``(1600, 1000)``.

    Raises:
        UserError: Not two positive integers joined by x.
    """
    found = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not found or not (100 <= int(found.group(1)) <= 8000 and 100 <= int(found.group(2)) <= 8000):
        raise UserError(f"--size {text!r}: expected WIDTHxHEIGHT in pixels, e.g. 1600x1000 (100 to 8000 each)")
    return int(found.group(1)), int(found.group(2))


def estimate_view(opts: argparse.Namespace) -> RunView:
    """Run ``rfmpose predict`` with candidates on the estimate flags (into a temporary folder) and
    read what it wrote."""
    from rfmpose.cli import _quote, compose_config
    from rfmpose.tasks import predict

    with tempfile.TemporaryDirectory(prefix="rfmpose_view_") as tmp:
        output = Path(tmp) / "estimate.json"
        overrides = [f"predict.{key}={_quote(value)}" for key in ("ckpt", "input", "category", "depth", "mask",
                                                                  "intrinsics")
                     if (value := getattr(opts, key, None)) is not None]
        if opts.instance is not None:
            overrides.append(f"++predict.instance={_quote(opts.instance)}")
        if opts.ranker is not None:
            overrides.append(f"ranker={opts.ranker}")
        overrides += [f"predict.output={_quote(str(output))}", "++predict.candidates=true"]
        cfg = compose_config("predict", overrides)
        with contextlib.redirect_stdout(io.StringIO()):  # its "see them: rfmpose view ..." is not for here
            predict.run(cfg)
        view = load_run(output)
    source = opts.input or opts.depth
    view.title = f"estimate of {Path(str(source)).name} with {opts.ckpt or 'the bundled model'} " \
                 f"({len(view.objects())} objects)"
    return view


def _view_of(opts: argparse.Namespace) -> RunView:
    given = [f"--{key}" for key in ESTIMATE_FLAGS if getattr(opts, key, None) is not None]
    if opts.path is not None and given:
        raise UserError(f"give either PATH ({opts.path}) or an estimate to run ({', '.join(given)}), not both")
    if opts.path is None and not (opts.input or opts.depth or opts.mask):
        raise UserError("nothing to view: give PATH (a run folder of rfmpose eval or track, or predict's .json) or "
                        "an input to estimate: --input F.npz, or --depth D.png --mask M.png --intrinsics fx,fy,cx,cy")
    return load_run(opts.path) if opts.path is not None else estimate_view(opts)


def _check_choices(view: RunView, opts: argparse.Namespace) -> None:
    if opts.object is not None and all(o.index != opts.object for o in view.objects()) and view.kind != "track":
        indices = [o.index for o in view.objects()]
        raise UserError(f"--object {opts.object}: the run has objects {min(indices)} to {max(indices)}")
    if opts.frame is not None and not 0 <= opts.frame < len(view.frames):
        raise UserError(f"--frame {opts.frame}: the run has frames 0 to {len(view.frames) - 1}")
    for flag, value in (("--max-rot-err", opts.max_rot_err), ("--max-trans-err", opts.max_trans_err)):
        if not value > 0:
            raise UserError(f"{flag} {value}: expected a positive threshold")
    if opts.points is not None and opts.points < 1:
        raise UserError(f"--points {opts.points}: expected at least 1 point")


def _start_server(viser: Any, host: str, port: int) -> Any:
    """A viser server on ``host:port`` (its banner silenced: the viewer prints its own line).

    Raises:
        UserError: The port was taken between the check and the start.
    """
    from rfmpose.viewer.safety import guard_origins

    guard_origins(host)
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host=host, port=port, verbose=False)
    if port != 0 and server.get_port() != port:
        _stop(server)
        raise UserError(f"port {port} on {host} is in use; choose another with --port N, or --port 0")
    return server


def _stop(server: Any) -> None:
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()


def main(opts: argparse.Namespace) -> int:
    """``rfmpose view``: load the run, start the server, print its URL and serve until Ctrl-C (or
    write ``--screenshot`` and exit)."""
    from rfmpose.viewer.app import ViewerApp

    size = parse_size(opts.size) if opts.screenshot else None
    if opts.screenshot:
        _check_screenshot_path(opts.screenshot)
    view = _view_of(opts)
    _check_choices(view, opts)
    if opts.points is not None:
        view.max_frame_points = opts.points
    viser = import_viser()
    port = opts.port if opts.port is not None else (0 if opts.screenshot else DEFAULT_PORT)
    check_port(opts.host, port)
    server = _start_server(viser, opts.host, port)
    try:
        app = ViewerApp(view, server, opts.max_rot_err, opts.max_trans_err, frame=opts.frame,
                        object_index=opts.object, look=opts.look)
        host = "localhost" if opts.host in ("0.0.0.0", "::") else opts.host
        url = f"http://{host}:{server.get_port()}"
        if opts.screenshot:
            from rfmpose.viewer.screenshot import take_screenshot

            out = take_screenshot(url, app.expected_nodes(), opts.screenshot, *size, glyphs=app.expected_glyphs())
            print(f"rfmpose view: wrote {out} ({view.title})")
            return 0
        print(f"rfmpose view: {url}  ({view.title}; Ctrl-C stops it)", flush=True)
        _serve()
    finally:
        _stop(server)
    return 0


def _serve() -> None:
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        print("rfmpose view: stopped")


def _check_screenshot_path(path: str) -> None:
    """Refuse a ``--screenshot`` that cannot be made (before any work): not a .png in a writable
    folder, or no Chromium."""
    from rfmpose.fileio import check_writable
    from rfmpose.viewer.browser import require_chromium

    out = Path(path).expanduser()
    if out.suffix.lower() != ".png":
        raise UserError(f"--screenshot {path}: expected a .png file path")
    if out.is_dir() or not out.parent.is_dir():
        raise UserError(f"--screenshot {path}: expected a file in an existing folder")
    check_writable(out)
    require_chromium()
