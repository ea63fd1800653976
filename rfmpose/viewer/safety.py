"""What keeps a run folder from running code in the viewer's page, and foreign pages out.

Threat model (docs/reliability.md): the viewer serves one user on their own machine; the run
folders it shows may come from someone else. So:

- every string read from a run (categories, method and model names, candidate info, paths)
  reaches the page as literal text: :func:`markdown_text` for viser's markdown, which renders
  raw HTML, and :func:`html_text` for HTML blocks;
- the page's WebSocket accepts only connections whose ``Origin`` is the page's own and whose
  ``Host`` is a loopback name or the host the viewer was started on (:func:`guard_origins`),
  so another site open in the same browser cannot read the scene, nor reach it through a
  DNS-rebound name.
"""

from __future__ import annotations

import html
import re
import socket
from typing import Any
from urllib.parse import urlsplit

#: Markdown punctuation that could start a link, an image, emphasis or a block.
_MARKDOWN = re.compile(r"([\\`*_{}\[\]()#+!|~<>-])")

LOOPBACK_HOSTS = frozenset({"localhost", "127.0.0.1", "::1", "[::1]"})


def html_text(text: Any) -> str:
    """``text`` as literal characters inside HTML."""
    return html.escape(str(text), quote=True)


def markdown_text(text: Any) -> str:
    """``text`` as literal characters inside viser's markdown (no HTML, link or emphasis)."""
    return _MARKDOWN.sub(r"\\\1", html.escape(str(text), quote=False))


def allowed_hosts(bind_host: str) -> frozenset[str]:
    """Host names the page may be reached by: loopback, the bound host and this machine's name."""
    names = set(LOOPBACK_HOSTS) | {bind_host.lower(), socket.gethostname().lower()}
    return frozenset(n for n in names if n and n not in ("0.0.0.0", "::"))


def _host_name(netloc: str) -> str:
    return (urlsplit(f"//{netloc}").hostname or "").lower()


def origin_refusal(headers: Any, hosts: frozenset[str]) -> str | None:
    """Why a WebSocket upgrade with these request ``headers`` is refused, or None."""
    host = headers.get("Host") or ""
    name = _host_name(host)
    if name not in hosts and f"[{name}]" not in hosts:
        return f"host {host!r} is not this viewer's"
    origin = headers.get("Origin")
    if origin is not None and urlsplit(origin).netloc.lower() != host.lower():
        return f"origin {origin!r} is not this viewer's page ({host})"
    return None


def guard_origins(bind_host: str) -> None:
    """Make every WebSocket server started from now on in this process refuse foreign origins.

    viser opens its server through ``websockets.asyncio.server.serve`` and offers no hook of its
    own, so the ``process_request`` it passes is wrapped: an upgrade request that
    :func:`origin_refusal` refuses gets 403 before viser sees it.
    """
    import websockets.asyncio.server as ws_server

    hosts = allowed_hosts(bind_host)
    plain_serve = getattr(ws_server.serve, "_rfmpose_plain", ws_server.serve)

    def serve(*args: Any, process_request: Any = None, **kwargs: Any) -> Any:
        def checked(connection: Any, request: Any) -> Any:
            if str(request.headers.get("Upgrade", "")).lower() == "websocket":
                why = origin_refusal(request.headers, hosts)
                if why:
                    return connection.respond(403, f"rfmpose view: {why}\n")
            return process_request(connection, request) if process_request else None

        return plain_serve(*args, process_request=checked, **kwargs)

    serve._rfmpose_plain = plain_serve  # type: ignore[attr-defined]
    ws_server.serve = serve
