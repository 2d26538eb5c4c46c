"""RealSense D415 depth through pyrealsense2 (`pip install -e '.[realsense]'`; the wheel needs
libusb-1.0 on the host).

The depth stream (z16) is scaled to metres with the sensor's depth scale; the intrinsics are
the stream's (OpenCV convention: fx, fy, ppx, ppy); optionally the spatial, temporal and
hole-filling post-processing filters run on each frame (`hardware.depth_filters`). A recording
(`.db3` from librealsense 2.57 on, `.bag` before) plays back through the same pipeline with
`playback=PATH` (tests, offline bring-up).
"""

from __future__ import annotations

import time

import numpy as np

from hardware.interfaces import DepthFrame, DeviceTimeout, DeviceUnreachable
from rfusion_jax.config import Config
from rfusion_jax.types import Intrinsics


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
        rs = _rs()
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
        self._filters = [rs.spatial_filter(), rs.temporal_filter(),
                         rs.hole_filling_filter()] if hw.depth_filters else []

    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def frame(self) -> DepthFrame:
        timeout_ms = int(1000 * self.hw.call_timeout_s)
        try:
            frames = self._pipeline.wait_for_frames(timeout_ms)
        except RuntimeError as e:
            raise DeviceTimeout(self.name, self.address, f"no frame within {timeout_ms} ms "
                                f"({e})") from None
        depth = frames.get_depth_frame()
        for f in self._filters:
            depth = f.process(depth)
        image = np.asanyarray(depth.get_data()).astype(np.float32) * self.scale
        return DepthFrame(image, self._intrinsics, time.monotonic())

    def close(self) -> None:
        try:
            self._pipeline.stop()
        except RuntimeError:  # already stopped
            pass
