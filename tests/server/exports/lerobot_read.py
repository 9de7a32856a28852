"""Run by `.venv-lerobot/bin/python` (LeRobot 0.4.4): open a local dataset with LeRobot's own
`LeRobotDataset`, offline, and print what it reads as JSON. Not a test module itself.
With `--every-frame`: also every frame's (episode, frame index) and GoPro image mean."""

import json
import sys

from lerobot.datasets.lerobot_dataset import LeRobotDataset

root = sys.argv[1]
every_frame = "--every-frame" in sys.argv[2:]
ds = LeRobotDataset("local/vitamin", root=root, video_backend="pyav")
fps = ds.fps
windowed = LeRobotDataset(
    "local/vitamin",
    root=root,
    video_backend="pyav",
    delta_timestamps={"action": [0, 1 / fps, 2 / fps], "observation.images.gopro": [-1 / fps, 0]},
)
last = ds[len(ds) - 1]
w = windowed[10]
every = []
if every_frame:
    for i in range(len(ds)):
        item = ds[i]
        every.append(
            (
                [int(item["episode_index"]), int(item["frame_index"])],
                float(item["observation.images.gopro"].mean()),
            )
        )
print(
    json.dumps(
        {
            "every": [e[0] for e in every],
            "gopro_means": [e[1] for e in every],
            "frames": len(ds),
            "episodes": ds.num_episodes,
            "fps": fps,
            "cameras": ds.meta.camera_keys,
            "task": ds[0]["task"],
            "state_0": ds[0]["observation.state"].tolist(),
            "gopro_0_mean": ds[0]["observation.images.gopro"].mean(dim=(1, 2)).tolist(),
            "gopro_shape": list(ds[0]["observation.images.gopro"].shape),
            "tactile_shape": list(ds[0]["observation.images.tactile_left"].shape),
            "last": [int(last["episode_index"]), int(last["frame_index"])],
            "window_action": list(w["action"].shape),
            "window_gopro": list(w["observation.images.gopro"].shape),
        }
    )
)
