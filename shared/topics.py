"""MCAP topic names and message schemas (docs/contract.md, "MCAP channels")."""

from __future__ import annotations

import json
from typing import Final

SYNC_IMAGE: Final = "/sync/image"
TACTILE_LEFT_IMAGE: Final = "/tactile/left/image"
TACTILE_RIGHT_IMAGE: Final = "/tactile/right/image"
EPISODE: Final = "/episode"

# Stream name (manifest `streams[].name`) -> image topic.
STREAM_TOPICS: Final[dict[str, str]] = {
    "sync": SYNC_IMAGE,
    "tactile_left": TACTILE_LEFT_IMAGE,
    "tactile_right": TACTILE_RIGHT_IMAGE,
}

IMAGE_SCHEMA_NAME: Final = "foxglove.CompressedImage"
EPISODE_EVENT_SCHEMA_NAME: Final = "vitamin.EpisodeEvent"

EPISODE_EVENT_JSON_SCHEMA: Final[dict] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": EPISODE_EVENT_SCHEMA_NAME,
    "type": "object",
    "properties": {
        "episode": {"type": "integer", "minimum": 0},
        "event": {"type": "string", "enum": ["start", "stop"]},
    },
    "required": ["episode", "event"],
}


def episode_event_schema_bytes() -> bytes:
    return json.dumps(EPISODE_EVENT_JSON_SCHEMA, separators=(",", ":")).encode()
