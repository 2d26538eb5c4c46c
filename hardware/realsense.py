"""RealSense D415 depth through pyrealsense2 (`pip install -e '.[realsense]'`; the wheel needs
libusb-1.0 on the host).

Range. A D4 camera matches at most 126 disparities (Intel's depth-camera tuning guide: MinZ =
focal length (px) × baseline / 126), so its nearest depth grows with the image width: with the
D415's 55 mm baseline and 65° field of view, about 0.44 m at 1280×720, 0.29 m at 848×480 (the
default here) and 0.22 m at 640×360. The camera works 0.3-0.5 m above the pile (the grasp view
is 0.4 m above the estimate), so the connection is refused when the stream's own focal length
puts MinZ beyond `hardware.camera_near_m`; the far end (several metres) is never the limit.

The depth stream (z16) is scaled to metres with the sensor's depth scale; the intrinsics are
the stream's (OpenCV convention: fx, fy, ppx, ppy). With `hardware.depth_filters` the spatial
(edge-preserving) filter runs on each frame; the temporal filter (which blends a vantage
point's frame with the previous pose's) and hole filling (which invents depth where training
uses 0 = invalid) are never used. Each frame is stamped with its own timestamp: host-clock
domains (global or system time, ms since the epoch) are mapped onto `time.monotonic()`, the
camera's hardware clock through `DeviceClock`. A recording (`.db3` from librealsense
2.57 on, `.bag` before) plays back through the same pipeline with `playback=PATH`.
"""

from __future__ import annotations

import time

import numpy as np

from hardware.interfaces import (
    DepthFrame,
    DeviceClock,
    DeviceTimeout,
    DeviceUnreachable,
    HardwareError,
)
from rfusion_jax.config import Config
from rfusion_jax.types import Intrinsics

D415_BASELINE_M = 0.055
MAX_DISPARITY = 126  # D4 vision processor, disparity shift 0


def min_depth(fx: float) -> float:
    """The nearest depth (m) a D415 measures at focal length `fx` (px): fx · baseline / 126."""
    return fx * D415_BASELINE_M / MAX_DISPARITY


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        raise ImportError(f"the RealSense driver needs pyrealsense2 ({e}): pip install -e "
                          "'.[realsense]' (and libusb-1.0 on Linux)") from None
    return rs


class RealSenseCamera:
    """The `DepthCamera` Protocol on a D415 (or a recording of one)."""

    name = "RealSense D415"

    def __init__(self, cfg: Config, playback: str | None = None):
        rs = self._rs = _rs()
        hw = self.hw = cfg.hardware
        self.address = f"file {playback}" if playback else f"USB serial {hw.camera_serial or 'any'}"
        self._pipeline = rs.pipeline()
        config = rs.config()
        if playback:
            config.enable_device_from_file(str(playback), repeat_playback=False)
        else:
            if hw.camera_serial:
                config.enable_device(hw.camera_serial)
            config.enable_stream(rs.stream.depth, hw.camera_width, hw.camera_height,
                                 rs.format.z16, hw.camera_fps)
        try:
            profile = self._pipeline.start(config)
        except RuntimeError as e:
            raise DeviceUnreachable(self.name, self.address, f"no depth stream ({e}); check the "
                                    "USB 3 cable and the serial number") from None
        device = profile.get_device()
        if playback:
            device.as_playback().set_real_time(False)
        self.scale = float(device.first_depth_sensor().get_depth_scale())
        i = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
        self._intrinsics = Intrinsics(int(i.width), int(i.height), float(i.fx), float(i.fy),
                                      float(i.ppx), float(i.ppy))
        if not playback and min_depth(i.fx) > hw.camera_near_m:
            self.close()
            raise HardwareError(self.name, self.address, f"at {i.width}x{i.height} (fx "
                                    f"{i.fx:.0f} px) the nearest depth is "
                                f"{min_depth(i.fx):.2f} m, beyond hardware.camera_near_m = "
                                f"{hw.camera_near_m:g} m: stream 848x480 or lower")
        self._filters = [rs.spatial_filter()] if hw.depth_filters else []
        self._clock = DeviceClock()  # the camera's hardware clock on this host's

    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def _stamp(self, frame) -> float:
        """The frame's own timestamp (ms) on this host's `time.monotonic()`."""
        ts = frame.get_timestamp() / 1000.0
        if frame.get_frame_timestamp_domain() != self._rs.timestamp_domain.hardware_clock:
            return time.monotonic() - (time.time() - ts)  # a host-clock domain
        self._clock.observe(ts)
        return self._clock.host(ts)

    def frame(self) -> DepthFrame:
        timeout_ms = int(1000 * self.hw.call_timeout_s)
        try:
            frames = self._pipeline.wait_for_frames(timeout_ms)
        except RuntimeError as e:
            raise DeviceTimeout(self.name, self.address, f"no frame within {timeout_ms} ms "
                                f"({e})") from None
        depth = frames.get_depth_frame()
        stamp = self._stamp(depth)
        for f in self._filters:
            depth = f.process(depth)
        image = np.asanyarray(depth.get_data()).astype(np.float32) * self.scale
        return DepthFrame(image, self._intrinsics, stamp)

    def close(self) -> None:
        try:
            self._pipeline.stop()
        except RuntimeError:  # already stopped
            pass
