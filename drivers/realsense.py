"""Intel RealSense D435 RGB-D camera (a :class:`harvester.hardware.Camera`).

``pyrealsense2`` is an optional extra, imported lazily in the constructor: without it this
module still imports and :class:`RealSenseCamera` raises a ``HardwareError`` telling how to
install it. Depth is aligned to the colour stream and returned in metres.
"""

from __future__ import annotations

import importlib
import time
from typing import Any

import numpy as np

from harvester.config import CameraConfig
from harvester.hardware import CameraIntrinsics, HardwareError, RGBDFrame
from harvester.logs import get_logger

log = get_logger(__name__)

INSTALL_HINT = "pip install pyrealsense2 (or the project's 'realsense' extra)"


def _import_rs() -> Any:
    try:
        return importlib.import_module("pyrealsense2")
    except ImportError as exc:
        raise HardwareError(
            f"the RealSense camera driver needs pyrealsense2, which is not installed: "
            f"{INSTALL_HINT}"
        ) from exc


class RealSenseCamera:
    """A D435 streaming aligned colour (RGB8) and depth (Z16) at ``config``'s size."""

    def __init__(self, config: CameraConfig | None = None, fps: int = 30,
                 serial_number: str | None = None, timeout: float = 1.0) -> None:
        self.config = config or CameraConfig()
        self.timeout = timeout
        rs = _import_rs()
        self._rs = rs
        cfg = rs.config()
        if serial_number:
            cfg.enable_device(serial_number)
        w, h = self.config.width, self.config.height
        cfg.enable_stream(rs.stream.color, w, h, rs.format.rgb8, fps)
        cfg.enable_stream(rs.stream.depth, w, h, rs.format.z16, fps)
        self._pipeline = rs.pipeline()
        try:
            profile = self._pipeline.start(cfg)
        except RuntimeError as exc:
            raise HardwareError(f"cannot start the RealSense pipeline ({w}x{h} @ {fps} Hz): "
                                f"{exc}") from exc
        self._align = rs.align(rs.stream.color)
        depth_sensor = profile.get_device().first_depth_sensor()
        self._depth_scale = float(depth_sensor.get_depth_scale())  # metres per unit
        stream = profile.get_stream(rs.stream.color).as_video_stream_profile()
        i = stream.get_intrinsics()
        self._intrinsics = CameraIntrinsics(i.width, i.height, i.fx, i.fy, i.ppx, i.ppy)
        self._frame_id = 0
        log.info("realsense_started", width=i.width, height=i.height, fps=fps)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    def capture(self) -> RGBDFrame:
        """One aligned frame; ``HardwareError`` when none arrives within ``timeout`` s."""
        try:
            frames = self._pipeline.wait_for_frames(int(self.timeout * 1000))
        except RuntimeError as exc:
            raise HardwareError(f"RealSense: no frame within {self.timeout} s: {exc}") from exc
        aligned = self._align.process(frames)
        color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
        if not color or not depth:
            raise HardwareError("RealSense: frame set without colour or depth")
        rgb = np.asanyarray(color.get_data()).copy()
        z = np.asanyarray(depth.get_data()).astype(np.float32) * self._depth_scale
        z[(z < self.config.min_depth) | (z > self.config.max_depth)] = 0.0
        self._frame_id += 1
        return RGBDFrame(rgb=rgb, depth=z, intrinsics=self._intrinsics,
                         timestamp=time.monotonic(), frame_id=self._frame_id)

    def close(self) -> None:
        try:
            self._pipeline.stop()
        except RuntimeError:
            pass
