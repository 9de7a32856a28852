"""Every export format, listed once."""

from __future__ import annotations

from server.exports import lerobot, pretrain, umi
from server.exports.errors import ExportError
from server.exports.spec import ExportFormat

FORMATS: dict[str, ExportFormat] = {
    f.name: f for f in (umi.FORMAT, lerobot.FORMAT, pretrain.FORMAT)
}


def get_format(name: str) -> ExportFormat:
    if name not in FORMATS:
        raise ExportError(f"unknown export format {name!r} (known: {', '.join(FORMATS)})")
    return FORMATS[name]
