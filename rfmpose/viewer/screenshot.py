"""``rfmpose view --screenshot OUT.png``: the viewer's page rendered in headless Chromium.

The page is captured once its scene tree (what the browser received from the server) holds
every node the viewer drew, so a screenshot never shows half a scene.
"""

from __future__ import annotations

import time
from pathlib import Path

from rfmpose.errors import UserError

#: Seconds a headless page may take to load the viewer and receive the scene.
LOAD_TIMEOUT_S = 90.0
#: Seconds given to the renderer after the scene has arrived (software WebGL uploads the clouds).
SETTLE_S = 0.5


def take_screenshot(url: str, nodes: list[str], out: str | Path, width: int = 1600, height: int = 1000,
                    glyphs: int = 0) -> Path:
    """Load ``url`` in headless Chromium, wait for the scene nodes ``nodes`` and for ``glyphs``
    label glyphs to be drawn, write a PNG.

    Raises:
        UserError: No Chromium, or the page did not show the scene in time.
    """
    from rfmpose.fileio import atomic_write
    from rfmpose.viewer.browser import BrowserError, HeadlessBrowser

    out = Path(out).expanduser()
    try:
        with HeadlessBrowser(width, height) as browser:
            browser.open(url)
            browser.wait_for_nodes(nodes, timeout=LOAD_TIMEOUT_S)
            time.sleep(SETTLE_S)
            png = browser.screenshot(glyphs, timeout=LOAD_TIMEOUT_S)
    except BrowserError as exc:
        raise UserError(f"--screenshot {out}: {exc}") from None
    with atomic_write(out, "wb") as fh:
        fh.write(png)
    return out
