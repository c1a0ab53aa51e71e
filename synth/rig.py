"""The SynthTown sensor rig: one front pinhole camera and a 32-beam LiDAR on the roof.

This calibration is written to every SynthTown dataset's calib.json and shipped as
sensordata/rig_files/synthtown.json, the service's default rig (a test keeps the two equal).
Vehicle frame = LiDAR frame (x forward, y left, z up), origin at the LiDAR, ``LIDAR_HEIGHT_M`` above
the road.
"""

from __future__ import annotations

import numpy as np

from sensordata.geometry import R_CAM_LIDAR, Calibration, Intrinsics

LIDAR_HEIGHT_M = 1.8
CAMERA_IN_LIDAR_M = np.array([0.3, 0.0, -0.2])  # camera centre in the LiDAR frame
IMAGE_WIDTH, IMAGE_HEIGHT = 320, 240
HORIZONTAL_FOV_DEG = 90.0


def synthtown_calibration() -> Calibration:
    f = (IMAGE_WIDTH / 2.0) / np.tan(np.radians(HORIZONTAL_FOV_DEG) / 2.0)
    intrinsics = Intrinsics(
        fx=float(f),
        fy=float(f),
        cx=(IMAGE_WIDTH - 1) / 2.0,
        cy=(IMAGE_HEIGHT - 1) / 2.0,
        width=IMAGE_WIDTH,
        height=IMAGE_HEIGHT,
    )
    T = np.eye(4)
    T[:3, :3] = R_CAM_LIDAR
    T[:3, 3] = -R_CAM_LIDAR @ CAMERA_IN_LIDAR_M
    return Calibration(intrinsics=intrinsics, T_cam_lidar=T)


SYNTHTOWN_CALIBRATION = synthtown_calibration()
