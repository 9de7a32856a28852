"""Finger-tag clips made independently of the width stage, with the true width per frame.

Nothing here comes from the stage or from `synth.gopro_session`: the lens is UMI's
Kannala-Brandt fisheye (KB4) read from an OpenICC `gopro_intrinsics.json` and scaled to the
video by this module's own code; every supersampled pixel is a ray of that lens (the KB4
model inverted through a dense table), intersected with the tag's plane and coloured by the
tag cell it lands in. So cell edges are exact on the sensor, curved by the lens as they
would be, and no homography or OpenCV projection is involved. Frames are area-downsampled,
blurred like a lens, given sensor noise and compressed with H.264 at a GoPro-like bitrate.

The tags are UMI's finger tags (DICT_4X4_50 ids 0 and 1, 16 mm black square, a white
margin of 0.75-2 modules on a dark finger), symmetric about the camera's axis (UMI's
width rule), at depths around UMI's nominal 0.072 m, tilted a little, low in the view
down to near the image's lower edge. The true width is the x distance of the two tag
centres.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache
from pathlib import Path

import av
import cv2
import numpy as np

NTSC_60 = Fraction(60000, 1001)  # 59.94 fps
MARKER_M = 0.016  # UMI's finger tags: the black square, 6 modules
TAG_IDS = (0, 1)
INK, PAPER, FINGER = 22.0, 225.0, 55.0  # grey levels of printed black, white, finger plastic


@dataclass(frozen=True)
class KB4Lens:
    """Kannala-Brandt fisheye: r_d = theta (1 + k1 t^2 + k2 t^4 + k3 t^6 + k4 t^8)."""

    fx: float
    fy: float
    cx: float
    cy: float
    k: tuple[float, float, float, float]
    size: tuple[int, int]  # (w, h)

    @classmethod
    def from_openicc(cls, intrinsics: dict, size: tuple[int, int], aspect: bool = True):
        """UMI's OpenICC JSON, scaled to a video of `size` (same sensor area, as a GoPro
        scales its modes); `aspect=False` reads fy = fx as UMI's own code does."""
        i = intrinsics["intrinsics"]
        sx = size[0] / intrinsics["image_width"]
        sy = size[1] / intrinsics["image_height"]
        f = i["focal_length"]
        fy = f * (i.get("aspect_ratio", 1.0) if aspect else 1.0)
        ks = tuple(float(i[f"radial_distortion_{n}"]) for n in range(1, 5))
        return cls(f * sx, fy * sy, i["principal_pt_x"] * sx, i["principal_pt_y"] * sy, ks, size)

    def distort(self, theta: np.ndarray) -> np.ndarray:
        t2 = theta * theta
        k1, k2, k3, k4 = self.k
        return theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points -> (N, 2) pixels."""
        x, y, z = points[:, 0], points[:, 1], points[:, 2]
        r = np.hypot(x, y)
        theta = np.arctan2(r, z)
        scale = np.where(r > 0, self.distort(theta) / np.maximum(r, 1e-300), 1.0 / z)
        return np.stack([self.fx * x * scale + self.cx, self.fy * y * scale + self.cy], 1)

    @property
    def _inverse(self) -> tuple[np.ndarray, np.ndarray]:
        return _inverse_table(self.k)

    def rays(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Unit rays (..., 3) of pixels (u, v)."""
        a, b = (u - self.cx) / self.fx, (v - self.cy) / self.fy
        rd = np.hypot(a, b)
        table_rd, table_theta = self._inverse
        theta = np.interp(rd, table_rd, table_theta)
        s = np.where(rd > 0, np.sin(theta) / np.maximum(rd, 1e-300), 1.0)
        return np.stack([a * s, b * s, np.cos(theta)], -1)


@lru_cache(maxsize=8)
def _inverse_table(k: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    theta = np.linspace(0.0, 1.5, 300_001)  # linear interpolation error < 1e-10 rad
    t2 = theta * theta
    rd = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
    if np.any(np.diff(rd) <= 0):
        raise ValueError("the lens model is not monotonic up to 86 degrees")
    return rd, theta


@dataclass(frozen=True)
class Tag:
    """A finger tag: centre (m, camera frame) and rotation (columns: tag x, tag y, normal)."""

    marker_id: int
    centre: np.ndarray
    rotation: np.ndarray
    margin: float = 1.0  # white margin around the black square, in modules


@dataclass(frozen=True)
class FingerFrame:
    width_m: float  # the true x distance of the tag centres
    tags: tuple[Tag, ...]


def rotation(tilt_x_deg: float, tilt_y_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """A tag facing the camera (normal towards -z), tilted about x, y, then rolled."""
    ax, ay, az = np.radians([tilt_x_deg, tilt_y_deg, roll_deg])
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rx @ ry @ rz


@lru_cache(maxsize=8)
def tag_cells(marker_id: int) -> np.ndarray:
    """The marker as 6 x 6 cells (black border, 4 x 4 bits) of grey levels."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    marker = cv2.aruco.generateImageMarker(dictionary, marker_id, 6, borderBits=1)
    return np.where(marker > 127, PAPER, INK)


def finger_frames(
    n: int,
    seed: int,
    *,
    widths_m: tuple[float, float] = (0.025, 0.09),
    y_m: tuple[float, float] = (0.02, 0.11),
    z_m: tuple[float, float] = (0.066, 0.078),
    tilt_deg: float = 15.0,
    margin_modules: tuple[float, float] = (0.75, 2.0),
) -> list[FingerFrame]:
    """`n` gripper poses: widths spread over the range, heights from near the centre to near
    the lower edge of the view, depths within UMI's depth filter, random tilts and white
    margins (how the tags were cut out)."""
    rng = np.random.default_rng(seed)
    widths = rng.permutation(np.linspace(*widths_m, n))
    frames = []
    for w in widths:
        y, z = rng.uniform(*y_m), rng.uniform(*z_m)
        tags = []
        for marker_id, sign in zip(TAG_IDS, (-1, 1), strict=True):
            tilt = rng.uniform(-tilt_deg, tilt_deg, 3) * (1, 1, 0.3)
            centre = np.array([sign * w / 2, y, z])
            margin = rng.uniform(*margin_modules)
            tags.append(Tag(marker_id, centre, rotation(*tilt), margin))
        frames.append(FingerFrame(float(w), tuple(tags)))
    return frames


def _footprint(lens: KB4Lens, tag: Tag, half_m: float) -> tuple[int, int, int, int]:
    """Pixel box (x0, y0, x1, y1) holding the tag's finger plate, from its projected outline."""
    s = np.linspace(-half_m, half_m, 17)
    edge = np.concatenate([np.stack([s, np.full_like(s, c)], 1) for c in (-half_m, half_m)])
    outline = np.concatenate([edge, edge[:, ::-1]])
    pts = tag.centre + outline @ tag.rotation[:, :2].T
    uv = lens.project(pts)
    w, h = lens.size
    x0, y0 = np.floor(uv.min(0)).astype(int) - 2
    x1, y1 = np.ceil(uv.max(0)).astype(int) + 3
    return max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)


def render(
    frame: FingerFrame,
    lens: KB4Lens,
    rng: np.random.Generator,
    *,
    supersample: int = 6,
    blur_px: float = 0.6,
    noise: float = 1.5,
    finger: float = FINGER,
) -> np.ndarray:
    """One grey frame (uint8, h x w): a textured background with the two fingers' tags."""
    w, h = lens.size
    img = _background(lens.size, rng)
    module = MARKER_M / 6
    plate = 7 * module  # finger plate half size around the tag centre
    for tag in frame.tags:
        x0, y0, x1, y1 = _footprint(lens, tag, plate)
        if x1 <= x0 or y1 <= y0:
            continue
        ss = supersample
        u = x0 + (np.arange((x1 - x0) * ss) + 0.5) / ss - 0.5  # pixel centres at integers
        v = y0 + (np.arange((y1 - y0) * ss) + 0.5) / ss - 0.5
        d = lens.rays(*np.meshgrid(u, v))
        normal = tag.rotation[:, 2]
        depth = (tag.centre @ normal) / (d @ normal)
        hit = d * depth[..., None]  # where each ray meets the tag's plane
        local = (hit - tag.centre) @ tag.rotation[:, :2]
        col = np.floor(local[..., 0] / module + 3).astype(int)
        row = np.floor(local[..., 1] / module + 3).astype(int)
        inside = (col >= 0) & (col < 6) & (row >= 0) & (row < 6)
        on_paper = (np.abs(local) < (3 + tag.margin) * module).all(-1)
        on_plate = (np.abs(local) < plate).all(-1) & (depth > 0)
        on_plate &= hit[..., 0] * np.sign(tag.centre[0]) > 0  # each finger on its own side
        cells = tag_cells(tag.marker_id)
        value = np.where(on_paper, PAPER, finger)
        value = np.where(inside, cells[row.clip(0, 5), col.clip(0, 5)], value)
        light = 1.0 + 0.25 * local[..., 0] / plate - 0.1 * local[..., 1] / plate  # uneven light
        patch = img[y0:y1, x0:x1].repeat(ss, 0).repeat(ss, 1)
        patch = np.where(on_plate, value * light, patch)
        img[y0:y1, x0:x1] = patch.reshape(y1 - y0, ss, x1 - x0, ss).mean((1, 3))
    img = cv2.GaussianBlur(img, (0, 0), blur_px)
    img += rng.normal(0, noise, img.shape) + rng.normal(0, 0.01, img.shape) * img
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _background(size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A table-and-room-like texture: smooth shading with some fine detail, new each frame."""
    w, h = size
    coarse = cv2.resize(rng.uniform(60, 190, (9, 12)), (w, h), interpolation=cv2.INTER_CUBIC)
    fine = cv2.GaussianBlur(rng.normal(0, 25, (h, w)), (0, 0), 2.0)
    return (coarse + fine).astype(np.float64)


def write_clip(path: Path, images, size: tuple[int, int], bitrate: int = 6_000_000) -> Path:
    """Encode grey frames as H.264 (yuv420p) at `bitrate`, 59.94 fps, as a GoPro MP4 would."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=NTSC_60)
        cc = stream.codec_context
        cc.width, cc.height = size
        cc.pix_fmt = "yuv420p"
        cc.bit_rate = bitrate
        cc.options = {"preset": "veryfast", "g": "30", "bf": "2"}
        for index, gray in enumerate(images):
            frame = av.VideoFrame.from_ndarray(gray, format="gray").reformat(format="yuv420p")
            frame.pts = index
            frame.time_base = 1 / NTSC_60
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    return path


def render_clip(
    path: Path,
    frames: list[FingerFrame],
    lens: KB4Lens,
    *,
    seed: int = 0,
    bitrate: int = 6_000_000,
    **render_options,
) -> np.ndarray:
    """Write the frames as a clip at `path`; returns the true width per frame (m)."""
    rng = np.random.default_rng(seed)
    images = (render(f, lens, rng, **render_options) for f in frames)
    write_clip(path, images, lens.size, bitrate)
    return np.array([f.width_m for f in frames])
