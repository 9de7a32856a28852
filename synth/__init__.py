"""Builders of synthetic sessions, servers and clips for the tests, the demo and the
benchmarks. Not part of the installed distribution (the wheel ships shared/, device/ and
server/ only).

- `synth.recorded`: a whole session recorded by the real recorder from synthetic cameras.
- `synth.gopro_session`: session folders with a rendered GoPro clip and a known clock mapping.
- `synth.finger_tags`: finger-tag clips made independently of the gripper width stage
  (ray-cast through UMI's fisheye lens), with the true width per frame.
- `synth.live`: real servers in child processes, tokens, and quick session folders.
- `synth.derived_files`: stage outputs (SLAM trajectory, slam.json, gripper detections)
  written without running the stage.
"""
