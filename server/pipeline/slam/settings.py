"""ORB-SLAM3 settings files generated from the gripper config.

The camera comes from UMI's `gopro_intrinsics.json` (OpenICC fisheye: Kannala-Brandt
k1..k4), scaled to the SLAM resolution; the camera-IMU extrinsics (`IMU.T_b_c1`) and IMU
noise default to UMI's values for a GoPro 9/10/11 with the max lens mod (UMI's
`gopro10_maxlens_fisheye_setting_v1_720.yaml`). ORB-SLAM3's reader is strict: the file must
start with `%YAML:1.0`, counts (`Camera.fps`, `Camera.RGB`, sizes, ORB counts) must be
integers and every other number a real (so they are written with a decimal point).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import BaseModel, Field

from server.pipeline.gripper import fisheye_for
from shared.manifest import write_atomic

# UMI's camera-to-IMU transform for the GoPro 10 with the max lens mod (rows of 4x4).
UMI_T_B_C1 = (
    (0.00156717, -0.99997878, 0.00632289, -0.01321271),
    (-0.99996531, -0.00161881, -0.00817069, -0.00330095),
    (0.00818075, -0.00630987, -0.99994663, -0.05175258),
    (0.0, 0.0, 0.0, 1.0),
)


class ImuNoise(BaseModel):
    """IMU noise densities and random walks (UMI's OpenICC values by default)."""

    gyro: float = 0.0015  # rad/s^0.5
    accel: float = 0.017  # m/s^1.5
    gyro_walk: float = 5.0e-5  # rad/s^1.5
    accel_walk: float = 0.0055  # m/s^2.5
    frequency_hz: float = 200.0


class SlamSettings(BaseModel):
    """What goes into the settings file besides the camera."""

    width: int = 960
    height: int = 720
    fps: int = 60
    n_features: int = Field(2000, description="ORB features per frame (UMI: 1250)")
    scale_factor: float = 1.2
    n_levels: int = 8
    ini_th_fast: int = 20
    min_th_fast: int = 7
    far_points_m: float = 20.0
    T_b_c1: tuple[tuple[float, float, float, float], ...] = UMI_T_B_C1
    imu: ImuNoise = ImuNoise()


def _real(x: float) -> str:
    return f"{float(x):.10e}"


def settings_text(
    intrinsics: dict,
    s: SlamSettings,
    *,
    imu_rate_hz: float | None = None,
    load_atlas: str | None = None,
    save_atlas: str | None = None,
) -> str:
    """The settings YAML for a camera (UMI/OpenICC intrinsics dict) at `s.width` x `s.height`.

    Atlas names are relative to the child's working directory without `.osa`: ORB-SLAM3
    prefixes `./` and appends `.osa` itself.
    """
    cam = fisheye_for(intrinsics, (s.width, s.height))
    K, D = cam.K, cam.D.ravel()
    T = np.asarray(s.T_b_c1, np.float64)
    lines = [
        "%YAML:1.0",
        'File.version: "1.0"',
        'Camera.type: "KannalaBrandt8"',
        f"Camera1.fx: {_real(K[0, 0])}",
        f"Camera1.fy: {_real(K[1, 1])}",
        f"Camera1.cx: {_real(K[0, 2])}",
        f"Camera1.cy: {_real(K[1, 2])}",
        *(f"Camera1.k{i + 1}: {_real(D[i])}" for i in range(4)),
        f"Camera.width: {int(s.width)}",
        f"Camera.height: {int(s.height)}",
        f"Camera.fps: {int(s.fps)}",
        "Camera.RGB: 1",
        "IMU.T_b_c1: !!opencv-matrix",
        "   rows: 4",
        "   cols: 4",
        "   dt: f",
        "   data: [" + ", ".join(_real(v) for v in T.ravel()) + "]",
        f"IMU.NoiseGyro: {_real(s.imu.gyro)}",
        f"IMU.NoiseAcc: {_real(s.imu.accel)}",
        f"IMU.GyroWalk: {_real(s.imu.gyro_walk)}",
        f"IMU.AccWalk: {_real(s.imu.accel_walk)}",
        f"IMU.Frequency: {_real(imu_rate_hz or s.imu.frequency_hz)}",
        f"ORBextractor.nFeatures: {int(s.n_features)}",
        f"ORBextractor.scaleFactor: {_real(s.scale_factor)}",
        f"ORBextractor.nLevels: {int(s.n_levels)}",
        f"ORBextractor.iniThFAST: {int(s.ini_th_fast)}",
        f"ORBextractor.minThFAST: {int(s.min_th_fast)}",
        f"System.thFarPoints: {_real(s.far_points_m)}",
    ]
    if load_atlas:
        lines.append(f'System.LoadAtlasFromFile: "{load_atlas}"')
    if save_atlas:
        lines.append(f'System.SaveAtlasToFile: "{save_atlas}"')
    viewer = {
        "KeyFrameSize": 0.05, "KeyFrameLineWidth": 1.0, "GraphLineWidth": 0.9,
        "PointSize": 2.0, "CameraSize": 0.08, "CameraLineWidth": 3.0, "ViewpointX": 0.0,
        "ViewpointY": -0.7, "ViewpointZ": -3.5, "ViewpointF": 500.0, "imageViewScale": 1.0,
    }  # fmt: skip
    lines += [f"Viewer.{k}: {_real(v)}" for k, v in viewer.items()]
    return "\n".join(lines) + "\n"


def write_settings(path: Path, intrinsics: dict, s: SlamSettings, **kw) -> Path:
    write_atomic(Path(path), settings_text(intrinsics, s, **kw).encode())
    return Path(path)


def camera_to_body(s: SlamSettings) -> np.ndarray:
    """T_b_c1 as a 4x4 array (camera pose -> IMU body pose: T_wb = T_wc @ inv(T_b_c1))."""
    return np.asarray(s.T_b_c1, np.float64)
