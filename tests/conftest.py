import os
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
GRAMMARS = ROOT / "grammars"
DATASETS = ROOT / "datasets"


def scribbles_from(truth: np.ndarray, labels, step: int = 9) -> np.ndarray:
    """RGBA strokes: every ``step``-th row of each label's eroded region, in the label's colour."""
    from scipy import ndimage

    from workbench.classify import scribble_palette

    out = np.zeros((*truth.shape, 4), np.uint8)
    pal = scribble_palette(labels)
    rows = np.zeros(truth.shape, bool)
    rows[::step] = True
    for k in range(len(labels)):
        m = ndimage.binary_erosion(truth == k, iterations=3) & rows
        out[m, :3], out[m, 3] = pal[k], 255
    return out


CHROMIUM = "/usr/bin/chromium"  # Debian's; never `playwright install`
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]  # fmt: skip


@pytest.fixture(scope="session")
def browser():
    """One headless Chromium for every browser test."""
    playwright = pytest.importorskip("playwright.sync_api")
    with playwright.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PageClient:
    """A WebSocket client that speaks viser's protocol as its page does (msgpack messages), to
    send the server values the real page would never send."""

    def __init__(self, port: int, origin: str | None = None, **kw) -> None:
        import viser
        from websockets.sync.client import connect

        origin = f"http://127.0.0.1:{port}" if origin is None else origin
        self.ws = connect(f"ws://127.0.0.1:{port}", origin=origin or None,
                          subprotocols=[f"viser-v{viser.__version__}"], open_timeout=10, **kw)  # fmt: skip
        # viser counts a client as connected (and runs its callbacks) after its first camera report
        self.send({"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.0, 0.0, 5.0),
                   "fov": 1.0, "near": 0.01, "far": 1000.0, "image_height": 600, "image_width": 800,
                   "look_at": (0.0, 0.0, 0.0), "up_direction": (0.0, 1.0, 0.0)})  # fmt: skip

    def send(self, message: dict) -> None:
        import msgspec

        self.ws.send(msgspec.msgpack.encode(message))

    def update(self, handle, value) -> None:
        """What the page sends when a widget changes (a button click is ``True``)."""
        self.send({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": {"value": value}})

    def close(self) -> None:
        self.ws.close()


def wait_for(fn, timeout: float = 20.0, every: float = 0.05):
    """Poll ``fn`` until it returns something true (and return it), or fail after ``timeout``."""
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if out := fn():
            return out
        time.sleep(every)
    raise AssertionError(f"condition not met within {timeout} s")


def scene_copy(tmp_path, name: str = "three_blocks"):
    """A shipped scene copied into ``tmp_path/s`` (its grammar path made absolute), to edit."""
    import shutil

    dst = tmp_path / "s"
    shutil.copytree(DATASETS / name, dst)
    toml = (dst / "scene.toml").read_text()
    (dst / "scene.toml").write_text(toml.replace('"../../grammars', f'"{GRAMMARS}'))
    return dst


def run_cli(*args: str, timeout: float = 60, **kw):
    """``workbench ARGS`` in a fresh process (exit code, stdout, stderr); fails past ``timeout``."""
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "workbench.cli", *map(str, args)], capture_output=True, text=True,
                       timeout=timeout, **kw)  # fmt: skip
    return p.returncode, p.stdout, p.stderr
