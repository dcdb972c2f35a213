"""TEST FAKE of the pyrealsense2 subset ``diffusion_policy/env/real/realsense.py`` uses.

Same names and call shapes as librealsense's Python binding (context/query_devices/get_info,
config.enable_device/enable_stream, pipeline.start -> profile -> device.first_color_sensor,
sensor.supports/set_option, pipeline.try_wait_for_frames -> (ok, frameset), colour frame
get_data/get_timestamp (ms)/get_frame_timestamp_domain/get_frame_number, pipeline.stop). Frames are
synthetic (a moving gradient) captured at the configured fps and stamped at capture; global-time
stamps are host-clock ms once ``global_time_enabled`` is set, like the real camera; a consumer
that falls behind loses frames (frame-number gaps), as with the real pipeline's small queue.
Environment knobs for tests: ``FAKE_RS_SERIALS`` (comma-separated connected serials, default "111,222,333") and
``FAKE_RS_DROP_EVERY`` (skip every n-th frame number, default 0 = none).
"""
import enum
import os
import time

import numpy as np


class camera_info(enum.Enum):
    serial_number = 1
    name = 2


class stream(enum.Enum):
    color = 1
    depth = 2


class format(enum.Enum):  # noqa: A001 - the binding's name
    rgb8 = 1
    bgr8 = 2


class option(enum.Enum):
    global_time_enabled = 1


class timestamp_domain(enum.Enum):
    hardware_clock = 0
    system_time = 1
    global_time = 2


def _serials():
    return [s for s in os.environ.get("FAKE_RS_SERIALS", "111,222,333").split(",") if s]


class _Device:
    def __init__(self, serial):
        self.serial = serial
        self.sensor = _ColorSensor()

    def get_info(self, info):
        return self.serial if info == camera_info.serial_number else "Intel RealSense D435 (fake)"

    def first_color_sensor(self):
        return self.sensor


class _ColorSensor:
    def __init__(self):
        self.options = {}

    def supports(self, opt):
        return opt == option.global_time_enabled

    def set_option(self, opt, value):
        self.options[opt] = value


class context:
    def query_devices(self):
        return [_Device(s) for s in _serials()]


class config:
    def __init__(self):
        self.serial = None
        self.streams = []

    def enable_device(self, serial):
        self.serial = serial

    def enable_stream(self, stream_type, width, height, fmt, fps):
        self.streams.append((stream_type, width, height, fmt, fps))


class _Profile:
    def __init__(self, device):
        self.device = device

    def get_device(self):
        return self.device


class _ColorFrame:
    def __init__(self, data, t_ms, domain, number):
        self._data, self._t, self._domain, self._n = data, t_ms, domain, number

    def __bool__(self):
        return True

    def get_data(self):
        return self._data

    def get_timestamp(self):
        return self._t

    def get_frame_timestamp_domain(self):
        return self._domain

    def get_frame_number(self):
        return self._n


class _FrameSet:
    def __init__(self, color):
        self.color = color

    def get_color_frame(self):
        return self.color


class pipeline:
    def __init__(self):
        self.cfg = None
        self.device = None
        self.n = 0
        self.t_next = None

    def start(self, cfg):
        if cfg.serial not in _serials():
            raise RuntimeError(f"No device connected with serial {cfg.serial}")
        (stype, w, h, fmt, fps), = cfg.streams
        if stype != stream.color or fmt != format.rgb8:
            raise RuntimeError("fake: only rgb8 colour is modelled")
        self.cfg, self.w, self.h, self.period = cfg, w, h, 1.0 / fps
        self.device = _Device(cfg.serial)
        self.t_next = time.monotonic() + self.period
        return _Profile(self.device)

    def try_wait_for_frames(self, timeout_ms=5000):
        wait = self.t_next - time.monotonic()
        if wait > timeout_ms / 1000.0:
            time.sleep(timeout_ms / 1000.0)
            return False, None
        if wait > 0:
            time.sleep(wait)
        behind = int((time.monotonic() - self.t_next) / self.period)
        if behind > 0:  # a slow consumer: the camera kept capturing, older frames are gone
            self.t_next += behind * self.period
            self.n += behind
        t_capture = self.t_next
        self.t_next += self.period
        self.n += 1
        drop = int(os.environ.get("FAKE_RS_DROP_EVERY", "0"))
        if drop and self.n % drop == 0:
            self.n += 1  # this frame number never reaches the host
        global_time = self.device.sensor.options.get(option.global_time_enabled, 0)
        domain = timestamp_domain.global_time if global_time else timestamp_domain.hardware_clock
        # stamped at capture (a multiple of the frame period), not at delivery
        t_wall = time.time() - (time.monotonic() - t_capture)
        t_ms = t_wall * 1000.0 if global_time else (t_capture % 1e4) * 1000.0
        x = np.linspace(0, 255, self.w, dtype=np.float32)[None, :, None]
        img = np.broadcast_to((x + 4 * self.n) % 256, (self.h, self.w, 3)).astype(np.uint8)
        return True, _FrameSet(_ColorFrame(img, t_ms, domain, self.n))

    def stop(self):
        self.device = None
