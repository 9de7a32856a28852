"""UMI's tag inpainting: the gripper stage keeps the finger tags' corners per frame, and the
exports paint the tags over in the GoPro images (unless told not to); a session processed
before the corners were kept still exports, and says its tags were not inpainted."""

from __future__ import annotations

import json
import subprocess
import sys

import av
import cv2
import numpy as np
import pytest

from server.exports.inpaint import NOT_KEPT, SessionTags, block_tags, inpaint_tag
from server.exports.run import export_sessions, provenance_path
from server.pipeline.derived import GRIPPER_TAGS_NPZ, episode_frames_file
from synth.processed_session import copy_processed_session
from synth.tagged_session import SIZE, build_tagged_session

from .conftest import OPTIONS
from .umi_reader import load_into_memory

# a 480x480 centre crop of the 640x480 frames, not resized: the tags stay readable
CROP_X = (SIZE[0] - SIZE[1]) // 2
FULL = OPTIONS.model_copy(update={"image_size": (SIZE[1], SIZE[1])})
DETECTOR = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))


@pytest.fixture(scope="module")
def tagged(tmp_path_factory):
    return build_tagged_session(tmp_path_factory.mktemp("tagged"))


@pytest.fixture(scope="module")
def tags(tagged):
    with np.load(tagged.derived / GRIPPER_TAGS_NPZ) as z:
        return {k: z[k] for k in z.files}


def _umi_images(path) -> np.ndarray:
    return load_into_memory(path)["data"]["camera0_rgb"][:]


def _lerobot_images(root) -> np.ndarray:
    (video,) = (root / "videos" / "observation.images.gopro").rglob("*.mp4")
    with av.open(str(video)) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])


def _ids_seen(images: np.ndarray) -> list[set[int]]:
    out = []
    for img in images:
        _, ids, _ = DETECTOR.detectMarkers(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
        out.append(set() if ids is None else set(ids.ravel().tolist()))
    return out


def _quad_std(images: np.ndarray, tags: dict, first_frame: int) -> np.ndarray:
    """Per detection: the grey levels' spread inside the tag's quadrilateral, exported."""
    out = []
    scale = images.shape[1] / SIZE[1]  # the export's side over the crop's
    for frame, corners in zip(tags["frame"], tags["corners"], strict=True):
        img = cv2.cvtColor(images[frame - first_frame], cv2.COLOR_RGB2GRAY)
        inside = np.zeros(img.shape, np.uint8)
        quad = (corners - [CROP_X, 0] + 0.5) * scale - 0.5
        cv2.fillPoly(inside, [np.round(quad).astype(np.int32)], 1)
        out.append(img[inside.astype(bool)].std())
    return np.asarray(out)


def test_the_gripper_stage_keeps_every_frames_finger_tags(tagged, tags):
    (record,) = json.loads((tagged.derived / "episodes.json").read_text())
    with np.load(tagged.derived / episode_frames_file(0)) as z:
        frames = z["gopro_frame"]
    # both finger tags in every frame of the episode, numbered as the frame table is
    assert np.array_equal(tags["frame"], np.repeat(frames, 2))
    assert np.array_equal(tags["tag_id"], np.tile([0, 1], len(frames)))
    assert tags["corners"].shape == (2 * len(frames), 4, 2)
    assert tags["corners"].dtype == np.float32
    stamps = json.loads((tagged.derived / ".stamps.json").read_text())
    assert stamps["stages"]["gripper"]["version"] == 2


@pytest.fixture(scope="module")
def inpainted(tagged, tmp_path_factory):
    out = tmp_path_factory.mktemp("inpainted")
    return {
        name: export_sessions([tagged.session_dir], name, out / target, options=FULL)
        for name, target in (("umi", "d.zarr.zip"), ("pretrain", "p.zarr.zip"), ("lerobot", "lr"))
    }


@pytest.fixture(scope="module")
def kept(tagged, tmp_path_factory):
    """The umi export with inpainting turned off."""
    out = tmp_path_factory.mktemp("kept") / "d.zarr.zip"
    options = FULL.model_copy(update={"inpaint_tags": False})
    return export_sessions([tagged.session_dir], "umi", out, options=options)


@pytest.fixture(scope="module")
def images(inpainted, kept):
    """The GoPro images of each export, decoded."""
    out = {name: _umi_images(inpainted[name].path) for name in ("umi", "pretrain")}
    out["lerobot"] = _lerobot_images(inpainted["lerobot"].path)
    out["kept"] = _umi_images(kept.path)
    return out


def test_tags_are_painted_over_in_every_format(inpainted, images, tags):
    first = int(tags["frame"][0])
    with_tags = images["kept"]
    assert all(seen == {0, 1} for seen in _ids_seen(with_tags))
    before = _quad_std(with_tags, tags, first)
    assert before.min() > 40  # black and white cells
    for name in ("umi", "pretrain", "lerobot"):
        result = inpainted[name]
        assert len(images[name]) == len(with_tags)
        assert not any(_ids_seen(images[name])), name
        assert _quad_std(images[name], tags, first).max() < 8, name  # one colour (+ codec)
        record = result.provenance.tag_inpainting
        assert record["enabled"] is True
        (session,) = record["sessions"].values()
        assert session == {"inpainted": True, "detections": len(tags["frame"]),
                           "frames": len(set(tags["frame"])), "tag_ids": [0, 1]}  # fmt: skip


def test_outside_the_tags_the_image_is_unchanged(images, kept, tags):
    on, off = images["umi"], images["kept"]
    grown = np.zeros(on.shape[:3], bool)
    for frame, corners in zip(tags["frame"], tags["corners"], strict=True):
        centre = corners.mean(0)
        quad = centre + 1.6 * (corners - centre) - [CROP_X, 0]  # a margin for the codec
        layer = np.zeros(on.shape[1:3], np.uint8)
        cv2.fillPoly(layer, [np.round(quad).astype(np.int32)], 1)
        grown[frame - tags["frame"][0]] |= layer.astype(bool)
    diff = np.abs(on.astype(int) - off.astype(int)).max(-1)
    assert diff[~grown].mean() < 0.5
    assert kept.provenance.tag_inpainting["enabled"] is False
    (session,) = kept.provenance.tag_inpainting["sessions"].values()
    assert session["inpainted"] is False


def test_a_session_processed_before_the_corners_were_kept_still_exports(tagged, tags, tmp_path):
    old = copy_processed_session(tagged, tmp_path / "root")
    (old.derived / GRIPPER_TAGS_NPZ).unlink()
    out = tmp_path / "d.zarr.zip"
    run = subprocess.run(
        [sys.executable, "-m", "server.cli", "export", "--data", str(tmp_path / "root"),
         "--format", "umi", "--workers", "2", "--out", str(out), old.session_id],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    assert f"tags not inpainted: {old.session_id}: no derived/{GRIPPER_TAGS_NPZ}" in run.stdout
    images = _umi_images(out)  # 224x224 (the CLI's default): the tags' cells are 3 px
    assert images.shape[1:] == (224, 224, 3)
    assert _quad_std(images, tags, int(tags["frame"][0])).min() > 30  # still there
    record = json.loads(provenance_path(out).read_text())["tag_inpainting"]
    assert record["enabled"] is True
    assert record["sessions"] == {old.session_id: {"inpainted": False, "reason": NOT_KEPT}}


def test_inpaint_tag_fills_the_grown_quad_with_its_outlines_median():
    img = np.zeros((100, 120, 3), np.uint8)
    img[:, :] = (10, 200, 30)
    img[:, 72:] = (90, 90, 90)  # 4 of the outline's 16 samples (its right side) land here
    img[40:60, 50:70] = 255  # the "tag"
    corners = np.array([[50, 40], [70, 40], [70, 60], [50, 60]], np.float32)
    before = img.copy()
    inpaint_tag(img, corners)
    grown = np.zeros((100, 120), np.uint8)
    cv2.fillPoly(grown, [np.array([[46, 36], [74, 36], [74, 64], [46, 64]], np.int32)], 1)
    assert (img[grown == 1] == (10, 200, 30)).all()  # the median of the outline
    assert np.array_equal(img[grown == 0], before[grown == 0])


def test_a_blocks_tags_are_those_of_its_frames_by_row():
    corners = np.arange(5 * 8, dtype=np.float32).reshape(5, 4, 2)
    tags = SessionTags(np.array([9, 10, 10, 11, 13]), np.array([0, 0, 1, 0, 1]), corners)
    rows, got = block_tags(tags, np.arange(10, 14))
    assert rows.tolist() == [0, 0, 1, 3]
    assert np.array_equal(got, corners[1:])
    assert block_tags(None, np.arange(10, 14)) is None
