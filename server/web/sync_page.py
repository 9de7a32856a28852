"""The `/sync` marker page (docs/contract.md, "Sync markers").

The page draws one `DICT_4X4_1000` marker (ids 100-999) at a time on a canvas, each for a
random dwell (default 80-160 ms, `?dwell_min_ms=&dwell_max_ms=`), changing on
requestAnimationFrame. The bit patterns come from OpenCV's own dictionary (`/sync/markers.json`),
so the browser draws exactly the markers the aligner's detector reads.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from jinja2 import Environment, FileSystemLoader, select_autoescape

from shared.sync_markers import SYNC_DICTIONARY, SYNC_ID_MAX, SYNC_ID_MIN, render_marker

WEB_DIR = Path(__file__).resolve().parent
router = APIRouter()
_env = Environment(loader=FileSystemLoader(WEB_DIR / "templates"), autoescape=select_autoescape())


@cache
def marker_bits() -> dict[str, str]:
    """id -> 16 characters '0'/'1' (row-major 4x4 inner bits, '1' = white)."""
    out = {}
    for marker_id in range(SYNC_ID_MIN, SYNC_ID_MAX + 1):
        img = render_marker(marker_id, 8, SYNC_DICTIONARY)  # 8 px: one px per module
        inner = img[2:6, 2:6] > 127
        out[str(marker_id)] = "".join("1" if b else "0" for b in np.asarray(inner).ravel())
    return out


@router.get("/sync", response_class=HTMLResponse)
def sync_page(
    dwell_min_ms: float = Query(80.0, gt=0, le=10_000),
    dwell_max_ms: float = Query(160.0, gt=0, le=10_000),
) -> HTMLResponse:
    if dwell_min_ms > dwell_max_ms:
        raise HTTPException(422, "dwell_min_ms must not exceed dwell_max_ms")
    html = _env.get_template("sync.html").render(
        dwell_min_ms=dwell_min_ms, dwell_max_ms=dwell_max_ms
    )
    return HTMLResponse(html)


@router.get("/sync/markers.json")
def sync_markers() -> JSONResponse:
    return JSONResponse(
        {"dictionary": SYNC_DICTIONARY, "bits": marker_bits()},
        headers={"Cache-Control": "public, max-age=86400"},
    )


@router.get("/sync/sync.js")
def sync_script() -> FileResponse:
    return FileResponse(WEB_DIR / "static" / "sync.js", media_type="text/javascript")
