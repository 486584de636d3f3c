"""Camera capture that keeps time: one grab thread per camera, newest frame only.

A camera delivers frames at its own rate (an RTSP camera at 25 fps); the node
processes at `camera_rate_hz` (10 Hz). Read in the node loop, the driver's and
FFmpeg's buffers fill and every `read()` hands over an *old* frame stamped
"now". Here a thread per camera grabs continuously and keeps only the newest
frame; the node takes it when it runs:

    age of the frame used = t_process - t_exposure  <=  1 / fps + t_grab + t_process  (p99)

Stamps (seconds, the node's clock, `clock()` = time.time by default):

- V4L2 devices (integer sources): the driver's buffer timestamp, which
  OpenCV's V4L2 backend returns as CAP_PROP_POS_MSEC on CLOCK_MONOTONIC,
  mapped to the node clock (`clock() - (monotonic() - t_buffer)`); used when
  it lies within the last second, else host time;
- streams (rtsp://, http://) and files: OpenCV gives no wall-clock stamp
  (POS_MSEC is the stream's presentation time from its start), so the stamp is
  host time right after `grab()` returns, before the slower `retrieve()`
  decode: exposure + transport + demux latency late, never a buffered frame's
  arrival long ago. `GrabbedFrame.stamp_source` says which ("driver"/"host").

A video file stands in for a camera: it is paced at its own frame rate and,
with `loop_files`, replayed from the start at its end.

Health (`CameraCapture.health(now)`): "ok"; "starting" before the first
frame; "failed: <reason>" when the capture cannot open or has given no frame
for `fail_after_s`. A failed capture is reopened by its thread with
exponential backoff (`retry_min_s` doubling to `retry_max_s`); the node's
other cameras are not affected. Counters: `grabbed`, `dropped` (grabbed but
replaced by a newer one before the node took it), `stale` (node cycles with no
new frame), `reopens`; `decode_s` holds the recent stamp-to-decoded times.

`grab_thread = false` reads in the caller instead (the old way), kept only so
the difference can be measured (`sapcope bench capture`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from schemas.config.calibration_file import is_file_source
from schemas.config.perception import CaptureConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GrabbedFrame:
    """One frame: image (H, W, 3) uint8 BGR, stamp (s, node clock), seq (n-th frame grabbed)."""

    image: np.ndarray
    stamp: float
    seq: int
    stamp_source: str  # "driver" | "host"


def open_capture(source: int | str, cfg: CaptureConfig):
    """cv2.VideoCapture for a device index, a URL or a file, with FFmpeg timeouts for streams/files."""
    import cv2

    if isinstance(source, int):
        cap = cv2.VideoCapture(source)
        if cap.isOpened():
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        return cap
    params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, int(cfg.open_timeout_s * 1000),
              cv2.CAP_PROP_READ_TIMEOUT_MSEC, int(cfg.read_timeout_s * 1000)]
    return cv2.VideoCapture(source, cv2.CAP_FFMPEG, params)


class CameraCapture:
    """One camera read by its own grab thread (see module docstring)."""

    def __init__(self, source: int | str, camera_id: str, cfg: CaptureConfig, *,
                 clock: Callable[[], float] = time.time, start: bool = True) -> None:
        self.source: int | str = int(source) if isinstance(source, str) and source.isdigit() else source
        self.camera_id = camera_id
        self.cfg = cfg
        self.clock = clock
        self.is_file = isinstance(self.source, str) and is_file_source(self.source)
        self.counters = {"grabbed": 0, "dropped": 0, "stale": 0, "reopens": 0}
        self.decode_s: deque[float] = deque(maxlen=512)  # stamp -> frame decoded (retrieve), recent frames
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._frame: GrabbedFrame | None = None
        self._taken_seq = -1
        self._reason = "starting"
        self._last_frame_at: float | None = None
        self._thread: threading.Thread | None = None
        self._cap = None  # the caller-side capture of grab_thread = false
        self._t0 = clock()
        if start:
            self.start()

    # ---- the grab thread -------------------------------------------------
    def start(self) -> None:
        if not self.cfg.grab_thread or self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name=f"grab {self.camera_id}", daemon=True)
        self._thread.start()

    def _stamp(self, cap) -> tuple[float, str]:
        """The frame's stamp right after grab() (see module docstring)."""
        host = self.clock()
        if isinstance(self.source, int):
            import cv2

            t_buf = cap.get(cv2.CAP_PROP_POS_MSEC) * 1e-3
            lag = time.monotonic() - t_buf
            if t_buf > 0 and 0.0 <= lag < 1.0:
                return host - lag, "driver"
        return host, "host"

    def _publish(self, image: np.ndarray, stamp: float, src: str) -> None:
        with self._lock:
            if self._frame is not None and self._frame.seq > self._taken_seq:
                self.counters["dropped"] += 1
            seq = self.counters["grabbed"]
            self.counters["grabbed"] += 1
            self._frame = GrabbedFrame(image, stamp, seq, src)
            self._last_frame_at = self.clock()
            self._reason = "ok"

    def _run(self) -> None:
        import cv2

        backoff = self.cfg.retry_min_s
        first = True
        while not self._stop.is_set():
            if not first:
                self.counters["reopens"] += 1
            first = False
            cap = open_capture(self.source, self.cfg)
            if not cap.isOpened():
                cap.release()
                self._set_reason(f"cannot open {self.source}")
                self._stop.wait(backoff)
                backoff = min(2 * backoff, self.cfg.retry_max_s)
                continue
            fps = cap.get(cv2.CAP_PROP_FPS) if self.is_file else 0.0
            period = 1.0 / fps if self.is_file and 1.0 <= fps <= 240.0 else 0.0
            t_next = time.monotonic()
            got_any = False
            try:
                while not self._stop.is_set():
                    if period:  # a file plays like a camera: one frame per period
                        delay = t_next - time.monotonic()
                        if delay > 0 and self._stop.wait(delay):
                            break
                        t_next = max(t_next + period, time.monotonic() - period)
                    ok = cap.grab()
                    if not ok and self.is_file and self.cfg.loop_files and got_any:
                        cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                        ok = cap.grab()
                    if not ok:
                        self._set_reason("the stream ended" if self.is_file else "grab failed (stream lost)")
                        break
                    stamp, src = self._stamp(cap)
                    ok, image = cap.retrieve()
                    if not ok or image is None:
                        self._set_reason("retrieve failed")
                        break
                    self.decode_s.append(self.clock() - stamp)
                    got_any = True
                    backoff = self.cfg.retry_min_s
                    self._publish(image, stamp, src)
            finally:
                cap.release()
            if not self._stop.is_set():
                log.warning("camera %s: %s; reopening in %.2f s", self.camera_id, self._reason, backoff)
                self._stop.wait(backoff)
                backoff = min(2 * backoff, self.cfg.retry_max_s)

    def _set_reason(self, reason: str) -> None:
        with self._lock:
            self._reason = reason

    # ---- the node side ---------------------------------------------------
    def _read_inline(self) -> None:
        """grab_thread = false: one blocking grab + retrieve in the caller (buffered frames come out old)."""
        if self._cap is None or not self._cap.isOpened():
            if self._cap is not None:
                self._cap.release()
                self.counters["reopens"] += 1
            self._cap = open_capture(self.source, self.cfg)
            if not self._cap.isOpened():
                self._set_reason(f"cannot open {self.source}")
                return
        if not self._cap.grab():
            self._set_reason("grab failed")
            self._cap.release()
            return
        stamp, src = self._stamp(self._cap)
        ok, image = self._cap.retrieve()
        self.decode_s.append(self.clock() - stamp)
        if ok and image is not None:
            self._publish(image, stamp, src)

    def take(self) -> GrabbedFrame | None:
        """The newest frame if the node has not had it yet, else None (counted as stale)."""
        if not self.cfg.grab_thread:
            self._read_inline()
        with self._lock:
            f = self._frame
            if f is None or f.seq <= self._taken_seq:
                self.counters["stale"] += 1
                return None
            self._taken_seq = f.seq
            return f

    def health(self, now: float | None = None) -> str:
        """'ok', 'starting' or 'failed: <reason>' (see module docstring)."""
        now = self.clock() if now is None else now
        with self._lock:
            reason, last = self._reason, self._last_frame_at
        if last is None:
            if reason == "starting" and now - self._t0 < self.cfg.fail_after_s + self.cfg.open_timeout_s:
                return "starting"
            return f"failed: {reason if reason != 'starting' else 'no frame yet'}"
        if now - last > self.cfg.fail_after_s:
            why = reason if reason != "ok" else "no new frame"
            return f"failed: {why} ({now - last:.1f} s since the last frame)"
        return "ok"

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.cfg.open_timeout_s + self.cfg.read_timeout_s + 1.0)
            self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def __enter__(self) -> "CameraCapture":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
