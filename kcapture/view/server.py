"""Starting viser for kcapture: one web server per view, its banner kept off stdout (where
`kcapture run` streams JSON lines), and the page's common controls (pause, screenshot)."""

from __future__ import annotations

import contextlib
import logging
import sys
import threading
from dataclasses import dataclass
from typing import Final

import numpy as np

from kcapture.errors import KcaptureError

log = logging.getLogger(__name__)

DEFAULT_VIEW_HOST: Final = "127.0.0.1"
DEFAULT_VIEW_PORT: Final = 8080
SCREENSHOT_SIZE: Final = (1280, 720)  # (width, height) pixels asked of the browser


class ViewUnavailable(KcaptureError):
    """The web view cannot start (viser missing, or the port cannot be bound)."""


@dataclass(frozen=True)
class ViewAddress:
    host: str
    port: int

    @property
    def url(self) -> str:
        host = "localhost" if self.host in ("0.0.0.0", "") else self.host
        return f"http://{host}:{self.port}"


def start_server(host: str, port: int, title: str):
    """A running viser server on host:port (port 0: a free one) and its address. Raises
    ViewUnavailable when viser is not installed or the address cannot be bound."""
    try:
        import viser
    except ImportError as e:
        raise ViewUnavailable("the web view needs viser: pip install 'kcapture[view]'") from e
    try:
        with contextlib.redirect_stdout(sys.stderr):  # viser's banner: stdout is for data
            server = viser.ViserServer(host=host, port=port, label=title, verbose=False)
    except OSError as e:
        raise ViewUnavailable(f"cannot serve the view on {host}:{port} ({e.strerror or e})") from e
    address = ViewAddress(host, server.get_port())
    if port and address.port != port:
        log.warning("view: port %d is taken, serving on %d instead", port, address.port)
    return server, address


def stop_server(server) -> None:
    """Stop a viser server, its farewell kept off stdout too."""
    with contextlib.redirect_stdout(sys.stderr):
        server.stop()


def encode_png(image: np.ndarray) -> bytes:
    """An RGB(A) picture (h, w, 3|4) uint8 as PNG bytes."""
    import cv2

    image = np.ascontiguousarray(image[..., :3][..., ::-1])
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise KcaptureError("OpenCV could not encode the screenshot")
    return data.tobytes()


class Controls:
    """The page's pause button (freezes the view; capture goes on; `pause=False` leaves it out) and
    screenshot button (the browser renders the current view and downloads it as a PNG)."""

    def __init__(self, server, name: str = "kcapture_view", pause: bool = True):
        self.name = name
        self._paused = threading.Event()
        self.pause_button = (server.gui.add_button("Pause view", hint="freeze the view; capture goes on")
                             if pause else None)
        self.screenshot_button = server.gui.add_button("Screenshot", hint="download the current view as PNG")
        self.shots = 0

        if self.pause_button is not None:
            @self.pause_button.on_click
            def _(event) -> None:
                self.set_paused(not self.paused)

        @self.screenshot_button.on_click
        def _(event) -> None:
            if event.client is None:
                return
            w, h = SCREENSHOT_SIZE
            try:
                image = event.client.get_render(height=h, width=w, transport_format="png", timeout=10.0)
            except (RuntimeError, TimeoutError) as e:
                log.warning("view: screenshot failed (%s)", e)
                return
            self.shots += 1
            event.client.send_file_download(f"{self.name}_{self.shots:03d}.png", encode_png(image),
                                            save_immediately=True)

    @property
    def paused(self) -> bool:
        return self._paused.is_set()

    def set_paused(self, paused: bool) -> None:
        if paused:
            self._paused.set()
        else:
            self._paused.clear()
        if self.pause_button is not None:
            self.pause_button.label = "Resume view" if paused else "Pause view"


__all__ = ["start_server", "stop_server", "ViewAddress", "ViewUnavailable", "Controls", "encode_png",
           "DEFAULT_VIEW_HOST", "DEFAULT_VIEW_PORT"]
