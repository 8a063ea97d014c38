"""Does a run open in ns-viewer as a user sees it? Starts `ns-viewer --load-config` on loopback, opens it in
headless Chromium through the DevTools protocol, and keeps both what the server sent (its first rendered
frame, a JPEG/PNG inside viser's msgpack websocket messages) and what the browser drew (a screenshot), so
that "the viewer never sent a frame" and "the browser could not draw it" are told apart.

    .venv/bin/python -m siren_ns.bench.viewer_check RUN/config.yml --out bench_out/viewer
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


class ViewerCheckError(RuntimeError):
    """The viewer or the browser could not be started or reached."""


def find_chromium() -> Optional[str]:
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_port(port: int, proc: subprocess.Popen, timeout: float, what: str) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise ViewerCheckError(f"{what} exited with status {proc.returncode} before listening on port {port}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.25)
    raise ViewerCheckError(f"{what} did not listen on port {port} within {timeout:.0f} s")


def decode_image(data: bytes) -> Optional[np.ndarray]:
    """[H, W, 3] uint8 RGB of JPEG/PNG bytes, or None."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if img is None else img[..., ::-1]


def drawn_fraction(img: np.ndarray, tolerance: int = 12) -> float:
    """Fraction of pixels that differ by more than `tolerance` (any channel) from the image's most common colour:
    about 0 for a blank image or an empty scene's flat background, large where something is drawn."""
    flat = img.reshape(-1, img.shape[-1]).astype(np.int32)
    colours, counts = np.unique(flat // 4, axis=0, return_counts=True)
    mode = colours[counts.argmax()] * 4 + 2
    return float((np.abs(flat - mode).max(1) > tolerance).mean())


def background_frames(payload: bytes) -> list[bytes]:
    """Image bytes of every BackgroundImageMessage in one viser websocket frame (a msgpack list of messages,
    or one message)."""
    import msgspec

    try:
        doc = msgspec.msgpack.decode(payload)
    except msgspec.DecodeError:
        return []
    messages = doc if isinstance(doc, (list, tuple)) else [doc]
    return [m["rgb_bytes"] for m in messages
            if isinstance(m, dict) and m.get("type") == "BackgroundImageMessage" and m.get("rgb_bytes")]


class _DevTools:
    """The smallest DevTools-protocol client: numbered commands, events collected while waiting."""

    def __init__(self, ws_url: str, timeout: float):
        import websocket

        self.ws = websocket.create_connection(ws_url, timeout=timeout, suppress_origin=True)
        self.timeout = timeout
        self.next_id = 0
        self.events: list[dict] = []

    def send(self, method: str, session: Optional[str] = None, **params) -> dict:
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params}
        if session:
            msg["sessionId"] = session
        self.ws.send(json.dumps(msg))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise ViewerCheckError(f"DevTools {method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)

    def poll(self, seconds: float) -> list[dict]:
        """Events that arrive within `seconds` (and any collected before)."""
        import websocket

        self.ws.settimeout(seconds)
        try:
            while True:
                self.events.append(json.loads(self.ws.recv()))
        except websocket.WebSocketTimeoutException:
            pass
        finally:  # commands wait for their answer as long as the connection allows (a screenshot takes seconds)
            self.ws.settimeout(self.timeout)
        out, self.events = self.events, []
        return out

    def close(self) -> None:
        self.ws.close()


@dataclass
class ViewerCheck:
    """What the viewer sent and what the browser showed."""

    server_frames: int = 0
    """Background images (rendered frames) the viewer sent to the browser."""
    first_frame: Optional[np.ndarray] = None
    """The first one, decoded [H, W, 3]."""
    first_frame_seconds: Optional[float] = None
    """Seconds from the page's navigation to that frame."""
    screenshot: Optional[np.ndarray] = None
    """The page as the browser drew it, [H, W, 3]."""
    log: list[str] = field(default_factory=list)

    @property
    def frame_drawn(self) -> float:
        return 0.0 if self.first_frame is None else drawn_fraction(self.first_frame)

    @property
    def screenshot_drawn(self) -> float:
        """Drawn fraction of the screenshot's render area (the viewer's panel on the right left out)."""
        if self.screenshot is None:
            return 0.0
        return drawn_fraction(self.screenshot[:, : int(0.6 * self.screenshot.shape[1])])


def check_viewer(config: Path, timeout: float = 240.0, settle: float = 10.0, window: tuple[int, int] = (1280, 800),
                 chromium: Optional[str] = None, viewer_log: Optional[Path] = None, zoom_out: int = 0) -> ViewerCheck:
    """Start ns-viewer on `config` and Chromium on it; wait for the first rendered frame (at most `timeout` s),
    turn the mouse wheel `zoom_out` notches over the render area (as a user backs out of viser's default
    camera), wait `settle` s more, and take a screenshot. Both processes are stopped before returning."""
    chromium = chromium or find_chromium()
    if chromium is None:
        raise ViewerCheckError(f"no Chromium found (looked for {', '.join(CHROMIUM_NAMES)}; Debian: apt-get install "
                               "chromium)")
    port, cdp_port = free_port(), free_port()
    exe = Path(sys.executable).parent / "ns-viewer"
    cmd = [str(exe) if exe.exists() else "ns-viewer", "--load-config", str(config), "--viewer.websocket-port",
           str(port), "--viewer.websocket-host", "127.0.0.1"]
    log_file = open(viewer_log, "w") if viewer_log else subprocess.DEVNULL
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    viewer = subprocess.Popen(cmd, stdout=log_file, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    profile = tempfile.mkdtemp(prefix="siren-chromium-")
    browser = None
    result = ViewerCheck()
    try:
        _wait_for_port(port, viewer, timeout, "ns-viewer")
        browser = subprocess.Popen(
            [chromium, "--headless=new", "--no-sandbox", "--disable-gpu-sandbox", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", "--no-first-run", "--no-default-browser-check",
             f"--user-data-dir={profile}", f"--remote-debugging-port={cdp_port}",
             f"--window-size={window[0]},{window[1]}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        _wait_for_port(cdp_port, browser, 60, "chromium")
        with urllib.request.urlopen(f"http://127.0.0.1:{cdp_port}/json/list", timeout=10) as r:
            pages = [t for t in json.load(r) if t.get("type") == "page"]
        if not pages:
            raise ViewerCheckError("chromium opened no page")
        tools = _DevTools(pages[0]["webSocketDebuggerUrl"], timeout=30)
        try:
            tools.send("Network.enable")
            tools.send("Page.enable")
            # viser's client talks to the server from a web worker: its websocket is seen only in the
            # worker's own session, attached here as it starts
            tools.send("Target.setAutoAttach", autoAttach=True, waitForDebuggerOnStart=False, flatten=True)
            t0 = time.monotonic()
            tools.send("Page.navigate", url=f"http://127.0.0.1:{port}")
            t_shot = None
            while time.monotonic() - t0 < timeout and (t_shot is None or time.monotonic() < t_shot):
                for ev in tools.poll(1.0):
                    if ev.get("method") == "Target.attachedToTarget":
                        result.log.append(f"attached {ev['params']['targetInfo'].get('type')}")
                        try:
                            tools.send("Network.enable", session=ev["params"]["sessionId"])
                        except ViewerCheckError as e:  # a target gone again (a reload's old worker)
                            result.log.append(str(e))
                    if ev.get("method") != "Network.webSocketFrameReceived":
                        continue
                    resp = ev["params"]["response"]
                    if resp.get("opcode") != 2:
                        continue
                    for img in background_frames(base64.b64decode(resp["payloadData"])):
                        result.server_frames += 1
                        if result.first_frame is None:
                            result.first_frame = decode_image(img)
                            result.first_frame_seconds = time.monotonic() - t0
                            for _ in range(zoom_out):
                                tools.send("Input.dispatchMouseEvent", type="mouseWheel", x=window[0] // 3,
                                           y=window[1] // 2, deltaX=0, deltaY=200)
                            t_shot = time.monotonic() + settle
                if viewer.poll() is not None:
                    raise ViewerCheckError(f"ns-viewer exited with status {viewer.returncode}")
            png = base64.b64decode(tools.send("Page.captureScreenshot", format="png")["data"])
            result.screenshot = decode_image(png)
        finally:
            tools.close()
    finally:
        for proc in (browser, viewer):
            if proc is not None and proc.poll() is None:
                os.killpg(proc.pid, 15)
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, 9)
        if viewer_log:
            log_file.close()
        shutil.rmtree(profile, ignore_errors=True)
    return result


def main() -> None:
    import argparse

    from siren_ns.images import save_png
    import torch

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("config", type=Path, help="the run's config.yml")
    p.add_argument("--out", type=Path, default=Path("bench_out/viewer"), help="folder for frame.png, screenshot.png")
    p.add_argument("--timeout", type=float, default=240.0)
    p.add_argument("--settle", type=float, default=10.0, help="seconds from the first frame to the screenshot")
    p.add_argument("--zoom-out", type=int, default=0, help="mouse-wheel notches backing out of the default camera")
    a = p.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    r = check_viewer(a.config, timeout=a.timeout, settle=a.settle, viewer_log=a.out / "ns-viewer.log", zoom_out=a.zoom_out)
    for name, img in (("frame", r.first_frame), ("screenshot", r.screenshot)):
        if img is not None:
            save_png(a.out / f"{name}.png", torch.from_numpy(img.copy()).float() / 255)
    seconds = "none" if r.first_frame_seconds is None else f"{r.first_frame_seconds:.1f} s"
    print(f"server frames: {r.server_frames} (first after {seconds}, {100 * r.frame_drawn:.0f} % drawn); "
          f"screenshot render area {100 * r.screenshot_drawn:.0f} % drawn; written to {a.out}")


if __name__ == "__main__":
    main()
