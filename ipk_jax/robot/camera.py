"""Frame sources behind one small interface: a USB/IP camera or video file through OpenCV, and
the simulator's tip camera. `read(timeout_s)` returns a BGR uint8 frame or raises
`FrameTimeout`; the host loop treats that as a fault (stop, save, exit)."""

from __future__ import annotations

import abc
import importlib
import os
import queue
import threading
import time

import numpy as np

from ipk_jax.robot.errors import CameraError, FrameTimeout


class FrameSource(abc.ABC):
    """A camera: `read` the next frame (BGR, HxWx3 uint8) within `timeout_s`, else FrameTimeout."""

    @abc.abstractmethod
    def read(self, timeout_s: float) -> np.ndarray: ...

    def close(self) -> None:  # noqa: B027  optional
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def parse_source(spec: str | int):
    """'0' -> device index 0; anything else (path, URL, GStreamer pipeline) as given."""
    if isinstance(spec, int):
        return spec
    return int(spec) if spec.strip().isdigit() else spec


class OpenCVCamera(FrameSource):
    """`cv2.VideoCapture` on a device index, a video file or a stream URL.

    A reader thread pulls frames as they come. Live sources (a device index or a URL with '://')
    keep only the newest frame, so `read` never returns a stale one (it waits for a frame newer
    than the previous read); files are read in order, without dropping frames. The end of a file
    or a camera that stops delivering is a FrameTimeout on `read`.
    """

    def __init__(
        self, source: str | int, width: int | None = None, height: int | None = None, live: bool | None = None
    ):
        import cv2

        self.source = parse_source(source)
        self.live = live if live is not None else (isinstance(self.source, int) or "://" in str(self.source))
        self._cap = cv2.VideoCapture(self.source)
        if not self._cap.isOpened():
            raise CameraError(f"cannot open camera {source!r}")
        if self.live:
            self._cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        if width:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        if height:
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        self._frames: queue.Queue = queue.Queue(maxsize=1 if self.live else 4)
        self._halt = threading.Event()
        self.frames_read = 0
        self._thread = threading.Thread(target=self._pull, name="camera-reader", daemon=True)
        self._thread.start()

    def _pull(self) -> None:
        while not self._halt.is_set():
            ok, frame = self._cap.read()
            if not ok:
                if not self.live:
                    return  # end of file: reads now time out
                time.sleep(0.01)
                continue
            if self.live:
                try:
                    self._frames.get_nowait()  # drop the older frame
                except queue.Empty:
                    pass
                self._frames.put(frame)
            else:
                while not self._halt.is_set():
                    try:
                        self._frames.put(frame, timeout=0.1)
                        break
                    except queue.Full:
                        continue

    def read(self, timeout_s: float) -> np.ndarray:
        try:
            frame = self._frames.get(timeout=timeout_s)
        except queue.Empty:
            raise FrameTimeout(f"no frame from camera {self.source!r} within {timeout_s:g} s") from None
        self.frames_read += 1
        return frame

    def close(self) -> None:
        self._halt.set()
        self._thread.join(timeout=2.0)
        self._cap.release()


def ensure_offscreen_gl() -> None:
    """Make MuJoCo render without a display: EGL unless MUJOCO_GL says otherwise. MuJoCo picks
    its GL backend when first imported, so switch it again if it was imported before."""
    if not os.environ.get("MUJOCO_GL") and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"
    backend = os.environ.get("MUJOCO_GL", "")
    if backend in ("egl", "osmesa"):
        from mujoco.rendering.classic import gl_context

        if not gl_context.GLContext.__module__.startswith(f"mujoco.{backend}"):
            importlib.reload(gl_context)


class SimCamera(FrameSource):
    """The simulator's tip camera: renders the `SimWorld`'s current state with MuJoCo (960x720,
    the camera of the MJCF), converted to BGR as a real camera delivers it through OpenCV.

    `fast` leaves out shadows, reflections and the skybox: on a 2-core CPU (Mesa's llvmpipe) a
    frame then takes 66 ms at the median instead of 214 ms, which a real-time loop with a 0.2 s
    period cannot spend, and the target's detection moves by at most 0.008 in w and l, 0.7 in h
    (`benchmarks/realtime.py render`).

    `streaming` renders in a thread of its own whenever the world changes, as a camera streams
    frames whatever the host does; `read` returns the frame of the world's newest state (waiting
    while it is being rendered). Without it each `read` renders (lock-step: deterministic)."""

    def __init__(self, world, fast: bool = False, streaming: bool = False):
        self.world = world
        self.fast = fast
        self._renderer = None
        self.frames_read = 0
        self._thread: threading.Thread | None = None
        if streaming:
            self._frame: tuple[np.ndarray, int] | None = None  # (BGR frame, world version it shows)
            self._fresh = threading.Condition()
            self._halt = threading.Event()
            self._error: BaseException | None = None
            self._thread = threading.Thread(target=self._stream, name="sim-camera", daemon=True)
            self._thread.start()

    def render_rgb(self) -> np.ndarray:
        return self._render()[0]

    def _render(self) -> tuple[np.ndarray, int]:
        """The world's current state rendered (RGB), and its version."""
        import mujoco

        env = self.world.env
        model = env.robot.mj_model
        if self._renderer is None:
            ensure_offscreen_gl()
            self._data = mujoco.MjData(model)
            cam = env.config.camera
            self._renderer = mujoco.Renderer(model, height=cam.height, width=cam.width)
            if self.fast:
                for flag in (
                    mujoco.mjtRndFlag.mjRND_SHADOW,
                    mujoco.mjtRndFlag.mjRND_REFLECTION,
                    mujoco.mjtRndFlag.mjRND_SKYBOX,
                ):
                    self._renderer.scene.flags[flag] = 0
        snap = self.world.snapshot()
        d = self._data
        d.qpos[:], d.qvel[:] = snap["qpos"], snap["qvel"]
        d.mocap_pos[:], d.mocap_quat[:] = snap["mocap_pos"], snap["mocap_quat"]
        mujoco.mj_forward(model, d)
        self._renderer.update_scene(d, camera=env.robot.tip_camera)
        return self._renderer.render(), snap["version"]

    def _stream(self) -> None:
        try:  # the GL context belongs to this thread: made, used and closed here
            while not self._halt.is_set():
                if self._frame is not None and self._frame[1] == self.world.version:
                    time.sleep(0.002)
                    continue
                rgb, version = self._render()
                with self._fresh:
                    self._frame = (np.ascontiguousarray(rgb[..., ::-1]), version)
                    self._fresh.notify_all()
        except BaseException as err:  # noqa: BLE001  read() reports it
            with self._fresh:
                self._error = err
                self._fresh.notify_all()
        finally:
            self._close_renderer()

    def read(self, timeout_s: float) -> np.ndarray:
        if self._thread is None:
            frame = np.ascontiguousarray(self.render_rgb()[..., ::-1])
        else:
            wanted = self.world.version
            with self._fresh:
                ready = self._fresh.wait_for(
                    lambda: self._error is not None or (self._frame is not None and self._frame[1] >= wanted), timeout_s
                )
                if self._error is not None:
                    raise CameraError(f"the simulated camera failed: {self._error}")
                if not ready:
                    raise FrameTimeout(f"no frame from the simulated camera within {timeout_s:g} s")
                frame = self._frame[0]
        self.frames_read += 1
        return frame

    def _close_renderer(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def close(self) -> None:
        if self._thread is not None:
            self._halt.set()
            self._thread.join(timeout=5.0)
            self._thread = None
        else:
            self._close_renderer()


class FaultInjectingCamera(FrameSource):
    """Wraps a source to inject faults at given read indices (0-based): `drop` raises
    FrameTimeout (a lost frame), `hide` returns the frame with the target painted out (target
    lost), `interrupt` raises KeyboardInterrupt (Ctrl-C at that moment)."""

    def __init__(self, inner: FrameSource, drop=(), hide=(), interrupt=(), hide_from: int | None = None):
        self.inner = inner
        self.drop, self.hide, self.interrupt = set(drop), set(hide), set(interrupt)
        self.hide_from = hide_from
        self.reads = 0

    def read(self, timeout_s: float) -> np.ndarray:
        index = self.reads
        self.reads += 1
        if index in self.interrupt:
            raise KeyboardInterrupt
        if index in self.drop:
            raise FrameTimeout(f"injected: frame {index} lost")
        frame = self.inner.read(timeout_s)
        if index in self.hide or (self.hide_from is not None and index >= self.hide_from):
            from ipk_jax.robot.detection import DetectorConfig, colour_mask

            frame = frame.copy()
            frame[colour_mask(frame, DetectorConfig(kernel=0)) > 0] = (110, 100, 90)
        return frame

    def close(self) -> None:
        self.inner.close()
