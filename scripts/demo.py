"""`make demo`, stage 1: record a session from synthetic cameras with scripted presses.

Writes `demo-output/` afresh, then says where the session is, what it holds and how to
open it in Foxglove.
"""

from __future__ import annotations

import logging
import shutil
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from device.synthetic_session import record_synthetic_session  # noqa: E402

OUT = REPO / "demo-output"


def main() -> int:
    console = Console()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    shutil.rmtree(OUT, ignore_errors=True)
    console.print("[bold]Recording a synthetic session[/bold] (3 cameras, 3 episodes, ~25 s)")
    t0 = time.monotonic()
    session = record_synthetic_session(
        OUT / "sessions", on_step=lambda step: console.print(f"  {step}")
    )
    m = session.manifest
    console.print(f"\nSession [bold]{m.session_id}[/bold] in {time.monotonic() - t0:.0f} s")
    console.print(f"  folder   {session.session_dir}")
    for seg in m.segments:
        console.print(f"  segment  {seg.file}  {seg.bytes / 1e6:.1f} MB  sha256 {seg.sha256[:16]}…")
    table = Table("stream", "topic", "frames", "drops", "fps", "exposure")
    for s in m.streams:
        exposure = f"{s.exposure_us} us" if s.exposure_us else "auto"
        table.add_row(s.name, s.topic, str(s.frames), str(s.drops), f"{s.fps:g}", exposure)
    console.print(table)
    start_ns = int(m.started_at.timestamp() * 1e9)
    episodes = Table("episode", "start", "stop", "duration", "start_ns (session clock)")
    for e in m.episodes:
        stop = f"+{(e.stop_ns - start_ns) / 1e9:.2f} s" if e.stop_ns else "open"
        duration = f"{(e.stop_ns - e.start_ns) / 1e9:.2f} s" if e.stop_ns else ""
        episodes.add_row(
            str(e.index), f"+{(e.start_ns - start_ns) / 1e9:.2f} s", stop, duration, str(e.start_ns)
        )
    console.print(episodes)
    for i, (a, b) in enumerate(session.sync_windows_ns):
        changes = len(session.screen.changes_between(a, b))
        console.print(
            f"  sync phase {i}: markers from +{(a - start_ns) / 1e9:.1f} s "
            f"to +{(b - start_ns) / 1e9:.1f} s ({changes} changes)"
        )
    gaps = ", ".join(f"{g.stream} {g.reason}" for g in m.gaps) or "none"
    console.print(f"  gaps: {gaps}; session ended by: {m.end_reason}")
    first = session.session_dir / m.segments[0].file
    console.print(
        "\nOpen it in Foxglove: https://app.foxglove.dev → Open local file → "
        f"{first}\n(images on /sync/image, /tactile/left/image, /tactile/right/image; "
        "episode marks on /episode)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
