"""One process per camera: RealSense colour (or the sim cell's renders) into a shared-memory ring.

Each record is the frame resized to the training resolution, its capture time on the host's
monotonic clock (RealSense global time moved onto it, so the three cameras and the robot share
one clock), the
device frame number (gaps = dropped frames) and the time it reached the host. A full-resolution
MP4 can be written alongside, in the camera process. Readers never wait on a camera: staleness
and drops are judged from the ring (:meth:`CameraProcess.health`).
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import os
import time
import traceback
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from diffusion_policy.common.shm_ring import (RingHandle, SharedCommandQueue, SharedRing,
                                              make_specs)
from diffusion_policy.env.real import clock
from diffusion_policy.env.real.process_utils import ParentWatch, StopOnSignal, die_with_parent

log = logging.getLogger("chicgrasp.camera")

CAM_STOP, CAM_VIDEO_START, CAM_VIDEO_STOP = 0, 1, 2
CAM_CMD_SPECS = make_specs({"cmd": np.int64(0), "path": np.zeros((), "S512")})


@dataclass
class CameraConfig:
    """One camera (config list ``cameras``): ``key`` is its observation key."""

    key: str
    serial: str | None = None  # RealSense serial (rs-enumerate-devices); None: sim backend only
    width: int = 640
    height: int = 480
    fps: int = 30
    obs_hw: tuple = (96, 96)  # training resolution (height, width)
    stale_after_s: float = 0.25  # newest frame older than this: the camera has stalled
    history_s: float = 3.0

    def validate(self) -> None:
        if (self.width, self.height) not in ((640, 480), (848, 480), (1280, 720), (424, 240)):
            raise ValueError(f"camera {self.key}: {self.width}x{self.height} is not a RealSense "
                             "colour mode; use 640x480")
        if self.fps not in (6, 15, 30, 60):
            raise ValueError(f"camera {self.key}: fps={self.fps}; RealSense colour runs at "
                             "6/15/30/60")


def list_realsense_serials() -> list[str]:
    """Serial numbers of the connected RealSense devices (as ``rs-enumerate-devices`` shows)."""
    import pyrealsense2 as rs

    return [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]


class FrameSource(Protocol):
    """``open()``; ``read(timeout_s) -> (rgb (H, W, 3) uint8, t_wall_s, frame_number) | None``."""

    def open(self) -> None: ...

    def read(self, timeout_s: float): ...

    def close(self) -> None: ...


class RealSenseSource:
    """A RealSense D435/D415 colour stream with global-time (host clock) timestamps."""

    def __init__(self, cfg: CameraConfig):
        if not cfg.serial:
            raise ValueError(f"camera {cfg.key}: set its RealSense serial (cameras[].serial); "
                             "list them with rs-enumerate-devices -s")
        self.cfg = cfg
        self.pipe = None

    def open(self) -> None:
        import pyrealsense2 as rs

        self.rs = rs
        serials = list_realsense_serials()
        if self.cfg.serial not in serials:
            raise RuntimeError(f"camera {self.cfg.key}: RealSense {self.cfg.serial} not found "
                               f"(connected: {serials or 'none'}); check cameras[].serial and "
                               "the USB 3 cable")
        config = rs.config()
        config.enable_device(self.cfg.serial)
        config.enable_stream(rs.stream.color, self.cfg.width, self.cfg.height, rs.format.rgb8,
                             self.cfg.fps)
        self.pipe = rs.pipeline()
        profile = self.pipe.start(config)
        sensor = profile.get_device().first_color_sensor()
        if sensor.supports(rs.option.global_time_enabled):
            sensor.set_option(rs.option.global_time_enabled, 1)

    def read(self, timeout_s: float):
        ok, frames = self.pipe.try_wait_for_frames(int(timeout_s * 1000))
        if not ok:
            return None
        color = frames.get_color_frame()
        if not color:
            return None
        if color.get_frame_timestamp_domain() == self.rs.timestamp_domain.global_time:
            # ms on the host's wall clock: moved onto the monotonic clock the cell runs on
            t = clock.wall_to_monotonic(color.get_timestamp() / 1000.0)
        else:  # hardware clock only: fall back to the arrival time
            t = clock.now_s()
        return np.asanyarray(color.get_data()).copy(), t, int(color.get_frame_number())

    def close(self) -> None:
        if self.pipe is not None:
            self.pipe.stop()
            self.pipe = None


class SimFrameSource:
    """Frames the sim hardware renders for one camera (same timestamps: the monotonic clock)."""

    def __init__(self, handle: RingHandle):
        self.handle = handle
        self.ring = None
        self._count = 0

    def open(self) -> None:
        self.ring = SharedRing.attach(self.handle)

    def read(self, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while self.ring.count <= self._count:
            if time.monotonic() > deadline:
                return None
            time.sleep(0.002)
        self._count = self.ring.count
        f = self.ring.get_last()
        return f["rgb"], float(f["timestamp"]), int(f["frame_index"])

    def close(self) -> None:
        if self.ring is not None:
            self.ring.close()


def _resize(rgb: np.ndarray, hw) -> np.ndarray:
    if rgb.shape[:2] == tuple(hw):
        return rgb
    import cv2

    return cv2.resize(rgb, (int(hw[1]), int(hw[0])), interpolation=cv2.INTER_AREA)


class _Video:
    """Full-resolution MP4 of what the camera saw (written to a temp name, renamed on close)."""

    def __init__(self, path: str, fps: int):
        import imageio

        self.path, self.tmp = path, path + ".part.mp4"
        self.writer = imageio.get_writer(self.tmp, fps=fps, codec="libx264", quality=7,
                                         macro_block_size=1)

    def add(self, rgb):
        self.writer.append_data(rgb)

    def close(self):
        self.writer.close()
        os.replace(self.tmp, self.path)


def _camera_main(cfg: CameraConfig, source: FrameSource, ring_h, cmd_h, ready, errors,
                 parent_pid) -> None:
    die_with_parent()
    stop = StopOnSignal()
    parent = ParentWatch(parent_pid)
    ring = SharedRing.attach(ring_h)
    commands = SharedCommandQueue.attach(cmd_h)
    video = None
    try:
        source.open()
        ready.set()
        while not stop.requested and parent.alive():
            cmds = commands.get_all()
            for code, path in zip(cmds["cmd"], cmds["path"]):
                if code == CAM_STOP:
                    stop.requested = True
                elif code == CAM_VIDEO_START:
                    if video is not None:
                        video.close()
                    video = _Video(bytes(path).decode().rstrip("\x00"), cfg.fps)
                elif code == CAM_VIDEO_STOP and video is not None:
                    video.close()
                    video = None
            got = source.read(0.05)
            if got is None:
                continue
            rgb, t, idx = got
            ring.put({"rgb": _resize(rgb, cfg.obs_hw), "timestamp": t, "frame_index": idx,
                      "receive_time": clock.now_s()})
            if video is not None:
                video.add(rgb)
    except Exception as e:
        errors.put(f"{type(e).__name__}: {e}\n{traceback.format_exc()}")
        errors.close()
        errors.join_thread()
        ready.set()
    finally:
        if video is not None:
            video.close()
        source.close()
        ring.close()
        commands.close()


def camera_ring_specs(obs_hw) -> tuple:
    return make_specs({"rgb": np.zeros((int(obs_hw[0]), int(obs_hw[1]), 3), np.uint8),
                       "timestamp": 0.0, "frame_index": np.int64(0), "receive_time": 0.0})


class CameraProcess:
    """Owner-side handle of one camera process; ``source`` is a RealSense or sim frame source."""

    def __init__(self, cfg: CameraConfig, source: FrameSource, ctx=None):
        self.cfg = cfg
        self._ctx = ctx or mp.get_context("spawn")
        cap = max(8, int(cfg.fps * cfg.history_s))
        self.ring = SharedRing.create(camera_ring_specs(cfg.obs_hw), cap)
        self.commands = SharedCommandQueue.create(CAM_CMD_SPECS, 16)
        self._ready = self._ctx.Event()
        self._errors = self._ctx.Queue()
        self.process = self._ctx.Process(
            target=_camera_main, name=f"camera-{cfg.key}", daemon=True,
            args=(cfg, source, self.ring.handle, self.commands.handle, self._ready, self._errors,
                  os.getpid()))

    def start(self, timeout_s: float = 30.0, wait_first_frame: bool = True) -> "CameraProcess":
        self.process.start()
        if not self._ready.wait(timeout_s):
            self.stop()
            raise TimeoutError(f"camera {self.cfg.key} not ready within {timeout_s} s")
        try:
            err = self._errors.get(timeout=0.2 if self.process.is_alive() else 2.0)
        except Exception:
            err = None
        if err is not None:
            self.stop()
            raise RuntimeError(f"camera {self.cfg.key} failed: {err.splitlines()[0]}\n{err}")
        if wait_first_frame and not self.ring.wait_for_count(1, timeout_s):
            self.stop()
            raise TimeoutError(f"camera {self.cfg.key}: no frame within {timeout_s} s")
        return self

    def start_video(self, path: str) -> None:
        self.commands.put({"cmd": CAM_VIDEO_START, "path": np.array(path.encode(), "S512")})

    def stop_video(self) -> None:
        self.commands.put({"cmd": CAM_VIDEO_STOP, "path": np.array(b"", "S512")})

    def health(self, now_s: float | None = None, window: int = 30) -> dict:
        """``age_s`` of the newest frame, ``stale`` (older than ``stale_after_s``), ``dropped``
        (frame-number gaps over the last ``window`` frames)."""
        now_s = clock.now_s() if now_s is None else now_s
        if self.ring.count == 0:
            return {"age_s": float("inf"), "stale": True, "dropped": 0}
        f = self.ring.get_last_k(min(window, self.ring.capacity - 1),
                                 fields=("timestamp", "frame_index"))
        age = now_s - float(f["timestamp"][-1])
        gaps = np.diff(f["frame_index"])
        dropped = int(np.sum(np.maximum(gaps - 1, 0)))
        return {"age_s": age, "stale": age > self.cfg.stale_after_s, "dropped": dropped}

    def stop(self, timeout_s: float = 5.0) -> None:
        if self.process.is_alive():
            try:
                self.commands.put({"cmd": CAM_STOP, "path": np.array(b"", "S512")})
            except Exception:
                self.process.terminate()
            self.process.join(timeout_s)
            if self.process.is_alive():
                self.process.terminate()
                self.process.join(timeout_s)
        self.ring.close()
        self.commands.close()
        self._errors.close()
        self._errors.join_thread()
