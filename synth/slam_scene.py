"""A textured room filmed through a fisheye lens along a known trajectory, for SLAM tests,
the benchmark and the demo.

The room is a box (z up) with textured walls, floor and ceiling and a table whose top
carries UMI's table tag (ArUco id 13 of DICT_4X4_50, 0.16 m, with a white quiet zone).
Each frame is ray-cast: per pixel a ray through the Kannala-Brandt lens (the gripper
config's `gopro_intrinsics.json` scaled to the frame size, valid past 90 degrees), hit
against the box and the table top, and the textures sampled with one `cv2.remap`.

`ScenePath` is a smooth camera path above the table (camera-to-world poses, OpenCV camera
axes: x right, y down, z forward), the motion of a hand-held gripper. `write_imu`
writes what an IMU fixed to the camera measures along it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from server.pipeline.gripper import Fisheye
from shared.sync_markers import FINGER_DICTIONARY, render_marker

TABLE_TAG_ID = 13
TABLE_TAG_M = 0.16
GRAVITY = np.array([0.0, 0.0, -9.81])
MAX_FIELD_DEG = 100.0  # the lens images up to about this far off-axis; black beyond


def _texture(rng: np.random.Generator, w: int, h: int, base: int) -> np.ndarray:
    """Grey clutter with corners: multi-scale noise under random boxes, discs and strokes."""
    img = np.full((h, w), float(base), np.float32)
    for cells in (4, 16, 64):
        noise = rng.normal(0, 18, (max(2, h * cells // w), cells)).astype(np.float32)
        img += cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
    img = np.clip(img, 0, 255).astype(np.uint8)
    n = w * h // 900
    for _ in range(n):
        x, y = int(rng.integers(w)), int(rng.integers(h))
        s = int(rng.integers(4, 40))
        c = int(rng.integers(0, 256))
        kind = rng.integers(3)
        if kind == 0:
            cv2.rectangle(img, (x, y), (x + s, y + int(rng.integers(4, 40))), c, -1)
        elif kind == 1:
            cv2.circle(img, (x, y), s // 2, c, -1)
        else:
            pts = rng.integers(-s, s, (3, 2)) + [x, y]
            cv2.fillPoly(img, [pts.astype(np.int32)], c)
    return cv2.GaussianBlur(img, (0, 0), 0.8)


@dataclass(frozen=True)
class Room:
    """Box [0, size] (x, y, z metres) with a table top at `table_z` over `table` (x0,y0,x1,y1)."""

    size: tuple[float, float, float] = (4.0, 4.0, 2.6)
    table: tuple[float, float, float, float] = (1.2, 1.4, 2.8, 2.6)
    table_z: float = 0.75
    px_per_m: float = 250.0
    seed: int = 0
    tag: bool = True

    @property
    def tag_centre(self) -> np.ndarray:
        x0, y0, x1, y1 = self.table
        return np.array([(x0 + x1) / 2, (y0 + y1) / 2, self.table_z])


class RoomRenderer:
    """Grey fisheye frames of a `Room` from camera-to-world poses."""

    def __init__(self, room: Room, fisheye: Fisheye, blank_level: int | None = None) -> None:
        self.room = room
        self.fisheye = fisheye
        self._faces, self._offsets, self.atlas = self._build_atlas()
        self.rays, self.valid = _fisheye_rays(fisheye)  # (h, w, 3) unit rays, camera frame

    def _build_atlas(self):
        """One texture per surface, stacked vertically: (face sizes in m, pixel offsets)."""
        r = self.room
        rng = np.random.default_rng(r.seed)
        sx, sy, sz = r.size
        x0, y0, x1, y1 = r.table
        faces = {  # name: (width m, height m) of its texture, u/v along the face's axes
            "x0": (sy, sz), "x1": (sy, sz), "y0": (sx, sz), "y1": (sx, sz),
            "z0": (sx, sy), "z1": (sx, sy), "table": (x1 - x0, y1 - y0),
        }  # fmt: skip
        tiles, offsets, y = [], {}, 0
        width = round(max(w for w, _ in faces.values()) * r.px_per_m) + 2
        for i, (name, (wm, hm)) in enumerate(faces.items()):
            w, h = round(wm * r.px_per_m) + 2, round(hm * r.px_per_m) + 2
            tex = _texture(rng, w, h, base=70 + 17 * i)
            if name == "table" and r.tag:
                tex = self._with_tag(tex)
            tile = np.zeros((h, width), np.uint8)
            tile[:, :w] = tex
            tiles.append(tile)
            offsets[name] = y
            y += h
        return faces, offsets, np.vstack(tiles)

    def _with_tag(self, tex: np.ndarray) -> np.ndarray:
        """The table tag at the table's centre: marker 0.16 m, quiet zone around it."""
        ppm = self.room.px_per_m
        side = round(TABLE_TAG_M * 8 / 6 * ppm)  # the tile includes one module of quiet zone
        tile = cv2.resize(
            render_marker(TABLE_TAG_ID, 480, FINGER_DICTIONARY), (side, side), cv2.INTER_AREA
        )
        h, w = tex.shape
        y, x = (h - side) // 2, (w - side) // 2
        # texture rows run along +y: seen from above the rows flip, so the tile is flipped
        # to read right (tag frame = room axes: x, y on the table, z up)
        tex[y : y + side, x : x + side] = np.flipud(tile)
        return tex

    def render(self, T_wc: np.ndarray) -> np.ndarray:
        """The grey frame a camera at pose `T_wc` (camera-to-world 4x4) sees."""
        r = self.room
        d = cv2.transform(self.rays, T_wc[:3, :3].astype(np.float32))
        o = T_wc[:3, 3].astype(np.float32)
        ppm = np.float32(r.px_per_m)
        with np.errstate(divide="ignore", invalid="ignore"):
            # distance along the ray to the wall each axis runs into (positive inside the box)
            t = [np.where(d[..., a] > 0, r.size[a] - o[a], -o[a]) / d[..., a] for a in range(3)]
            t = [np.where(ta > 0, ta, np.inf).astype(np.float32) for ta in t]
            t_hit = np.minimum(np.minimum(t[0], t[1]), t[2])
            hx, hy, hz = (o[a] + d[..., a] * t_hit for a in range(3))
            on_x, on_y = t[0] == t_hit, t[1] == t_hit
            face = np.where(on_x, 0, np.where(on_y, 2, 4)) + (
                np.where(on_x, d[..., 0], np.where(on_y, d[..., 1], d[..., 2])) > 0
            )
            u = np.where(on_x, hy, hx)
            v = np.where(on_x | on_y, hz, hy)
            offs = np.array(
                [self._offsets[n] for n in ("x0", "x1", "y0", "y1", "z0", "z1")], np.float32
            )
            mapx = u * ppm + 1
            mapy = v * ppm + 1 + offs[face]
            if o[2] > r.table_z:
                tt = (r.table_z - o[2]) / d[..., 2]
                tx, ty = o[0] + d[..., 0] * tt, o[1] + d[..., 1] * tt
                x0, y0, x1, y1 = r.table
                on = (tt > 0) & (tt < t_hit) & (tx > x0) & (tx < x1) & (ty > y0) & (ty < y1)
                mapx = np.where(on, (tx - x0) * ppm + 1, mapx)
                mapy = np.where(on, (ty - y0) * ppm + 1 + self._offsets["table"], mapy)
        mapx[~self.valid] = -10  # outside the lens's field: black
        return cv2.remap(
            self.atlas,
            mapx.astype(np.float32),
            mapy.astype(np.float32),
            cv2.INTER_LINEAR,
            borderValue=0,
        )


def _fisheye_rays(cam: Fisheye) -> np.ndarray:
    """Unit ray per pixel through the Kannala-Brandt model (Newton on theta_d(theta))."""
    w, h = cam.size
    K, k = cam.K, cam.D.ravel()
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    mx, my = (xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1]
    rd = np.hypot(mx, my)
    theta = rd.copy()
    for _ in range(10):
        t2 = theta * theta
        f = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))) - rd
        df = 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
        theta = theta - f / df
    t2 = theta * theta
    residual = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))) - rd
    inside = (theta > 0) & (theta < np.radians(MAX_FIELD_DEG))
    valid = (np.abs(residual) < 1e-6) & inside | (rd == 0)
    phi = np.arctan2(my, mx)
    s = np.sin(theta)
    rays = np.stack([s * np.cos(phi), s * np.sin(phi), np.cos(theta)], -1).astype(np.float32)
    return rays, valid


@dataclass(frozen=True)
class ScenePath:
    """A smooth hand-held path looking at the table: position on a wobbly loop above the
    table's front edge, the optical axis on a point sliding over the table top."""

    room: Room = Room()
    radius_m: float = 0.35
    height_m: float = 0.45  # above the table
    period_s: float = 14.0
    seed: int = 0

    @cached_property
    def _phases(self) -> np.ndarray:
        return np.random.default_rng(self.seed).uniform(0, 2 * np.pi, 8)

    def position(self, t: np.ndarray) -> np.ndarray:
        c = self.room.tag_centre
        w = 2 * np.pi * np.asarray(t, np.float64)[..., None] / self.period_s
        p = self._phases
        x = c[0] + self.radius_m * np.sin(w[..., 0] + p[0]) + 0.05 * np.sin(2.3 * w[..., 0] + p[1])
        y = c[1] - 0.45 + 0.15 * np.sin(1.7 * w[..., 0] + p[2])
        z = c[2] + self.height_m + 0.08 * np.sin(1.3 * w[..., 0] + p[3])
        return np.stack([x, y, z], -1)

    def target(self, t: np.ndarray) -> np.ndarray:
        c = self.room.tag_centre
        w = 2 * np.pi * np.asarray(t, np.float64) / self.period_s
        p = self._phases
        x = c[0] + 0.25 * np.sin(0.9 * w + p[4])
        y = c[1] + 0.15 + 0.2 * np.sin(1.1 * w + p[5])
        return np.stack([x, y, np.full_like(x, c[2])], -1)

    def pose(self, t: float) -> np.ndarray:
        """Camera-to-world 4x4 at time t (s)."""
        return self.poses(np.array([t]))[0]

    def poses(self, t: np.ndarray) -> np.ndarray:
        pos, tgt = self.position(t), self.target(t)
        z = tgt - pos
        z /= np.linalg.norm(z, axis=-1, keepdims=True)
        x = np.cross(z, [0.0, 0.0, 1.0])  # camera x right, level with the floor
        x /= np.linalg.norm(x, axis=-1, keepdims=True)
        y = np.cross(z, x)
        T = np.tile(np.eye(4), (len(pos), 1, 1))
        T[:, :3, 0], T[:, :3, 1], T[:, :3, 2], T[:, :3, 3] = x, y, z, pos
        return T


def blank_frame(fisheye: Fisheye, level: int = 128) -> np.ndarray:
    """A frame with nothing to track (a lens cap, a white wall)."""
    w, h = fisheye.size
    return np.full((h, w), level, np.uint8)


# --- a session for the SLAM stage ----------------------------------------------------


@dataclass
class SlamClip:
    """What `write_slam_clip` rendered: the truth per GoPro frame."""

    session_dir: Path
    times: np.ndarray  # video time of each frame
    T_wc: np.ndarray  # (N, 4, 4) true camera-to-world poses (room frame)
    blank: np.ndarray  # (N,) frames rendered blank
    room: Room

    def tag_frame_truth(self) -> np.ndarray:
        """The true poses in the table tag's frame (x, y on the tag, z up out of the table)."""
        T_wt = np.eye(4)
        T_wt[:3, 3] = self.room.tag_centre
        return np.einsum("ij,njk->nik", np.linalg.inv(T_wt), self.T_wc)


def vocabulary_images(fisheye: Fisheye, n: int = 24, seed: int = 101) -> list[np.ndarray]:
    """Frames of a different room (other textures, another path) to train a vocabulary."""
    room = Room(seed=seed, size=(5.0, 4.5, 2.8), table=(1.5, 1.5, 3.3, 2.9))
    renderer = RoomRenderer(room, fisheye)
    path = ScenePath(room, seed=seed, period_s=10.0)
    return [renderer.render(T) for T in path.poses(np.linspace(0, 10, n))]


def write_slam_clip(
    session_dir: Path,
    fisheye: Fisheye,
    n_frames: int,
    *,
    fps: float = 59.94,
    blank: tuple[tuple[int, int], ...] = (),
    path: ScenePath | None = None,
    textured: bool = True,
    start_s: float = 0.0,
) -> SlamClip:
    """`raw/gopro/GX010001.MP4` of the room along `path` (frames in `blank` ranges flat)."""
    from synth.gopro_session import video_rate, write_gopro_chapters

    path = path or ScenePath()
    renderer = RoomRenderer(path.room, fisheye)
    rate = float(video_rate(fps))
    times = np.arange(n_frames) / rate
    poses = path.poses(times + start_s)
    is_blank = np.zeros(n_frames, bool)
    for a, b in blank:
        is_blank[a:b] = True
    if not textured:
        is_blank[:] = True
    frames = (
        (i, blank_frame(fisheye) if is_blank[i] else renderer.render(poses[i]))
        for i in range(n_frames)
    )
    out = Path(session_dir) / "raw" / "gopro"
    out.mkdir(parents=True, exist_ok=True)
    write_gopro_chapters(frames, out, fisheye.size, fps, 1 / 240)
    return SlamClip(Path(session_dir), times, poses, is_blank, path.room)


def write_slam_config(
    session_dir: Path, intrinsics: dict, size: tuple[int, int], **slam_yaml: object
) -> None:
    """A session's gripper config (UMI's files, with the table tag) and `raw/slam/slam.yaml`
    asking SLAM to run at `size` (the clips of the tests are already that small), with any
    other `SlamConfig` fields given."""
    import json

    import yaml

    raw = Path(session_dir) / "raw"
    (raw / "gripper").mkdir(parents=True, exist_ok=True)
    aruco = {
        "aruco_dict": {"predefined": "DICT_4X4_50"},
        "marker_size_map": {0: 0.016, 1: 0.016, TABLE_TAG_ID: TABLE_TAG_M},
    }
    (raw / "gripper" / "aruco_config.yaml").write_text(yaml.safe_dump(aruco))
    (raw / "gripper" / "gopro_intrinsics.json").write_text(json.dumps(intrinsics))
    (raw / "slam").mkdir(parents=True, exist_ok=True)
    (raw / "slam" / "slam.yaml").write_text(
        yaml.safe_dump({"settings": {"width": size[0], "height": size[1]}} | slam_yaml)
    )


def write_episodes(session_dir: Path, clip: SlamClip, frames: list[tuple[int, int]]) -> None:
    """`derived/episodes.json` with episodes over the given (first, last) GoPro frames."""
    from server.pipeline.derived import EPISODES_JSON
    from server.pipeline.episodes import EpisodeRecord

    records = [
        EpisodeRecord(
            index=i,
            start_ns=0,
            stop_ns=0,
            gopro_start_s=float(clip.times[a]),
            gopro_stop_s=float(clip.times[b]),
            valid=True,
            reason="",
            gopro_first_frame=a,
            gopro_last_frame=b,
            gopro_chapters=[],
            streams={},
            frames_file=None,
        )  # fmt: skip
        for i, (a, b) in enumerate(frames)
    ]
    derived = Path(session_dir) / "derived"
    derived.mkdir(parents=True, exist_ok=True)
    body = "[" + ",".join(r.model_dump_json() for r in records) + "]"
    (derived / EPISODES_JSON).write_text(body)


def ate(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float, float]:
    """(rmse m after a similarity alignment, path length m, the alignment's scale) over the
    rows where the estimate is finite."""
    from server.pipeline.slam.tag import umeyama

    ok = np.isfinite(T_est).all(axis=(1, 2))
    p, q = T_est[ok, :3, 3], T_true[ok, :3, 3]
    s, R, t = umeyama(p, q, with_scale=True)
    err = np.linalg.norm(q - (s * p @ R.T + t), axis=1)
    path = float(np.linalg.norm(np.diff(T_true[:, :3, 3], axis=0), axis=1).sum())
    return float(np.sqrt((err**2).mean())), path, s


def room_scene(
    fisheye: Fisheye,
    start_ns: int,
    path: ScenePath | None = None,
    fingers=None,
):
    """A `synth.gopro_session.Scene` (session ns -> grey frame): the room along `path` at
    (t - start_ns) seconds, with the finger markers of `fingers` (another Scene, drawn on
    a flat grey) laid over it."""
    path = path or ScenePath()
    renderer = RoomRenderer(path.room, fisheye)

    def scene(t_ns: int) -> np.ndarray:
        img = renderer.render(path.pose((t_ns - start_ns) / 1e9))
        if fingers is not None:
            over = fingers(t_ns)
            drawn = cv2.dilate((np.abs(over.astype(np.int16) - 90) > 6).astype(np.uint8), None)
            img = np.where(drawn > 0, over, img)
        return img

    return scene


def write_imu(
    session_dir: Path, path: ScenePath, duration_s: float, T_b_c: np.ndarray, rate_hz=200.0
) -> Path:
    """`derived/gopro_imu.npz` as the `imu` stage writes it: what an IMU rigidly mounted at
    `T_b_c` (camera -> body) from the camera measures along `path` (gyro rad/s, accel m/s^2
    with gravity, body axes), noise-free."""
    from server.pipeline.derived import IMU_NPZ

    t = np.arange(0.0, duration_s, 1 / rate_hz)
    T_cb = np.linalg.inv(T_b_c)
    dt = 1e-3
    T0, T1, T2 = (np.einsum("nij,jk->nik", path.poses(t + d), T_cb) for d in (-dt, 0.0, dt))
    r0, r2 = Rotation.from_matrix(T0[:, :3, :3]), Rotation.from_matrix(T2[:, :3, :3])
    gyro = (r0.inv() * r2).as_rotvec() / (2 * dt)
    acc_w = (T2[:, :3, 3] - 2 * T1[:, :3, 3] + T0[:, :3, 3]) / dt**2
    accel = np.einsum("nji,nj->ni", T1[:, :3, :3], acc_w - GRAVITY)
    out = Path(session_dir) / "derived" / IMU_NPZ
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, t_s=t, gyro=gyro, accel=accel)
    return out
