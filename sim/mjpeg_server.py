"""A loopback HTTP MJPEG camera for tests and benchmarks (`python -m sim.mjpeg_server`).

Serves `multipart/x-mixed-replace` JPEG frames at a fixed rate, as IP cameras
do, which OpenCV's FFmpeg backend reads (`http://127.0.0.1:PORT/stream.mjpg`).
Every frame carries its own send time: the wall-clock time in milliseconds,
modulo 2^24 (4.66 h), drawn as 24 black/white blocks of 40 x 40 px (two rows
of 12, most significant bit first, top-left), so a reader can measure the true
age of the frame it got (`frame_sent_at`). With `--video FILE` the blocks are
drawn over the file's frames (looped), else over a grey gradient.
"""

from __future__ import annotations

import argparse
import http.server
import socketserver
import threading
import time

import cv2
import numpy as np

BITS, BLOCK, PER_ROW = 24, 40, 12
WRAP_MS = 1 << BITS


def stamp_image(image: np.ndarray, t: float) -> np.ndarray:
    """image (H >= 80, W >= 480, 3) uint8 with the send time t (s) drawn into its top-left blocks."""
    out = image.copy()
    ms = int(round(t * 1000.0)) % WRAP_MS
    for b in range(BITS):
        r, c = divmod(b, PER_ROW)
        bit = (ms >> (BITS - 1 - b)) & 1
        out[r * BLOCK:(r + 1) * BLOCK, c * BLOCK:(c + 1) * BLOCK] = 255 if bit else 0
    return out


def frame_sent_at(image: np.ndarray, now: float) -> float:
    """The send time (s) drawn by `stamp_image`, unwrapped to the latest one not after now (+1 s)."""
    ms = 0
    for b in range(BITS):
        r, c = divmod(b, PER_ROW)
        m = image[r * BLOCK + 8:(r + 1) * BLOCK - 8, c * BLOCK + 8:(c + 1) * BLOCK - 8].mean()
        ms = (ms << 1) | int(m > 127)
    now_ms = int(now * 1000.0) + 1000
    base = now_ms - (now_ms - ms) % WRAP_MS
    return base / 1000.0


class _Frames:
    def __init__(self, fps: float, size: tuple[int, int], video: str | None) -> None:
        self.period = 1.0 / fps
        self.size = size
        self.cap = cv2.VideoCapture(video) if video else None
        w, h = size
        self.base = np.tile(np.linspace(60, 200, w, dtype=np.uint8)[None, :, None], (h, 1, 3))
        self.lock = threading.Lock()

    def next_image(self) -> np.ndarray:
        if self.cap is None:
            return self.base
        with self.lock:
            ok, img = self.cap.read()
            if not ok:
                self.cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                ok, img = self.cap.read()
        return cv2.resize(img, self.size) if ok else self.base


def make_server(port: int = 0, fps: float = 25.0, size: tuple[int, int] = (640, 480), video: str | None = None,
                host: str = "127.0.0.1") -> socketserver.ThreadingTCPServer:
    """A ThreadingHTTPServer (not started) serving /stream.mjpg; its port is server.server_address[1]."""
    frames = _Frames(fps, size, video)

    class Handler(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args) -> None:  # quiet
            pass

        def do_GET(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
            self.send_header("Cache-Control", "no-cache")
            self.end_headers()
            t_next = time.monotonic()
            try:
                while True:
                    delay = t_next - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    t_next = max(t_next + frames.period, time.monotonic() - frames.period)
                    img = stamp_image(frames.next_image(), time.time())
                    ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
                    data = jpg.tobytes()
                    self.wfile.write(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                                     + str(len(data)).encode() + b"\r\n\r\n" + data + b"\r\n")
                    self.wfile.flush()
            except (BrokenPipeError, ConnectionResetError, OSError):
                return

    class Server(http.server.ThreadingHTTPServer):
        daemon_threads = True
        allow_reuse_address = True

    return Server((host, port), Handler)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.mjpeg_server", description=__doc__.split("\n\n")[0])
    ap.add_argument("--port", type=int, default=8554)
    ap.add_argument("--fps", type=float, default=25.0)
    ap.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    ap.add_argument("--video", default=None, help="draw the stamps over this file's frames (looped)")
    args = ap.parse_args(argv)
    server = make_server(args.port, args.fps, tuple(args.size), args.video)
    print(f"serving http://127.0.0.1:{server.server_address[1]}/stream.mjpg at {args.fps} fps", flush=True)
    try:
        server.serve_forever(poll_interval=0.1)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
