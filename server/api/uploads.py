"""Resumable uploads: the tus 1.0 core protocol with creation, termination and checksum.

The stock `tuspy` client and tus-js-client/Uppy speak it unchanged. Received bytes are
written at the upload's offset and fsynced before the new offset is acknowledged; a PATCH
cut short by the client is kept up to the last byte the HTTP server handed over (unless it
carried a checksum, which then cannot be verified, so it is dropped). A finished upload is
checked (SHA-256 against the manifest, MCAP footer, or a readable video for GoPro files)
and moved into the session's `raw/` folder.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import errno
import hashlib
import logging
import os
import secrets
import shutil
from dataclasses import dataclass, field

import anyio
from fastapi import APIRouter, Depends, Header, Request, Response
from sqlalchemy import select
from starlette.requests import ClientDisconnect

from server.catalog import FileKind, FileState, SessionRow, Upload, UploadState, now
from server.context import ServerContext, get_context
from server.errors import (
    BadInput,
    ChecksumMismatch,
    Conflict,
    Forbidden,
    Gone,
    InsufficientStorage,
    NotFound,
    ServiceError,
    TooLarge,
    VersionMismatch,
)
from server.security import Principal, authenticate
from server.sessions import (
    accept_gopro,
    accept_segment,
    accepted_file,
    file_kind,
    segment_expectation,
)
from server.storage import fsync_dir

log = logging.getLogger(__name__)

TUS_VERSION = "1.0.0"
CHECKSUMS = {"sha1": hashlib.sha1, "sha256": hashlib.sha256, "md5": hashlib.md5}
WRITE_BLOCK = 4 << 20
INT64_MAX = 2**63 - 1
TUS_HEADERS = {"Tus-Resumable": TUS_VERSION}

router = APIRouter(prefix="/api/v1/uploads", tags=["uploads"])
TUS_RESUMABLE = Header(
    None, description="the tus version; others get 412", json_schema_extra={"enum": [TUS_VERSION]}
)


@dataclass
class Live:
    """Per-upload state kept while the server runs: a lock and the running SHA-256."""

    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    sha_offset: int = -1
    sha: object = None


def _check_version(tus_resumable: str | None) -> None:
    if tus_resumable != TUS_VERSION:
        raise VersionMismatch(f"Tus-Resumable must be {TUS_VERSION}, got {tus_resumable!r}")


def parse_metadata(header: str | None) -> dict[str, str]:
    """`key base64,key2 base64` -> dict; 400 on anything malformed."""
    out: dict[str, str] = {}
    for item in (header or "").split(","):
        item = item.strip()
        if not item:
            continue
        key, _, value = item.partition(" ")
        try:
            out[key] = base64.b64decode(value.strip(), validate=True).decode("utf-8")
        except (binascii.Error, UnicodeDecodeError) as exc:
            raise BadInput(f"Upload-Metadata value for {key!r} is not base64 UTF-8") from exc
    return out


@router.options("", status_code=204, summary="tus capabilities")
def options(ctx: ServerContext = Depends(get_context)) -> Response:
    return Response(
        status_code=204,
        headers={
            **TUS_HEADERS,
            "Tus-Version": TUS_VERSION,
            "Tus-Extension": "creation,termination,checksum",
            "Tus-Checksum-Algorithm": ",".join(CHECKSUMS),
            "Tus-Max-Size": str(ctx.settings.max_upload_bytes),
        },
    )


@router.post("", status_code=201, summary="create an upload (tus creation)")
def create_upload(
    upload_length: int = Header(..., ge=0, le=INT64_MAX, description="total bytes"),
    upload_metadata: str | None = Header(
        None, description="base64 pairs: session_id, filename, optional sha256"
    ),
    tus_resumable: str | None = TUS_RESUMABLE,
    principal: Principal = Depends(authenticate),
    ctx: ServerContext = Depends(get_context),
) -> Response:
    _check_version(tus_resumable)
    if upload_length > ctx.settings.max_upload_bytes:
        raise TooLarge(
            f"Upload-Length {upload_length} exceeds the limit of {ctx.settings.max_upload_bytes}"
        )
    meta = parse_metadata(upload_metadata)
    session_id, name = meta.get("session_id", ""), meta.get("filename", "")
    kind = file_kind(name)
    if kind is None:
        raise BadInput(f"file name {name!r} is not allowed: segment_NNNN.mcap or a GoPro .MP4 name")
    with ctx.catalog.session() as s:
        row = s.get(SessionRow, session_id) if session_id else None
        if row is None:
            raise NotFound(f"no session {session_id!r}; send its manifest first")
        if not principal.may_access(row.device_id):
            raise Forbidden(
                f"device {principal.name!r} may not upload to sessions of {row.device_id!r}"
            )
        done = _already_have(s, session_id, kind, name, upload_length, meta.get("sha256"))
        upload = Upload(
            id=secrets.token_hex(16),
            session_id=session_id,
            kind=kind,
            name=name,
            length=upload_length,
            offset=upload_length if done else 0,
            state=UploadState.DONE if done else UploadState.OPEN,
            token_id=principal.token_id,
        )
        if not done:
            _check_free_space(ctx, upload_length)
            _create_part(ctx, upload.id)
        s.add(upload)
    log.info("upload %s created: %s/%s %d bytes", upload.id, session_id, name, upload_length)
    headers = {**TUS_HEADERS, "Location": f"/api/v1/uploads/{upload.id}"}
    if done:
        headers["Upload-Offset"] = str(upload_length)
    return Response(status_code=201, headers=headers)


def _check_free_space(ctx: ServerContext, length: int) -> None:
    free = shutil.disk_usage(ctx.root.uploads).free
    floor = ctx.settings.min_free_bytes
    if free - length < floor:
        raise InsufficientStorage(
            f"the server's data disk has {free / 1e9:.2f} GB free; this upload of "
            f"{length / 1e9:.2f} GB would leave less than the floor of {floor / 1e9:.2f} GB "
            "(VITAMIN_MIN_FREE_BYTES); try again once space is freed"
        )


def _already_have(s, session_id: str, kind: str, name: str, length: int, sha: str | None):
    """True when the file is already accepted (re-sending it is a no-op)."""
    if kind == FileKind.SEGMENT:
        expected = segment_expectation(s, session_id, name)
        if length != expected.bytes:
            raise Conflict(f"{name}: Upload-Length {length} but the manifest says {expected.bytes}")
        return expected.state == FileState.ACCEPTED
    existing = accepted_file(s, session_id, kind, name)
    if existing is None:
        return False
    if sha is not None and sha != existing.sha256:
        raise Conflict(f"{name} is already in session {session_id} with other content")
    return sha is not None


def _create_part(ctx: ServerContext, upload_id: str) -> None:
    path = ctx.root.upload_part(upload_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "xb") as f:
        os.fsync(f.fileno())
    fsync_dir(path.parent)


def _load(ctx: ServerContext, principal: Principal, upload_id: str) -> Upload:
    with ctx.catalog.session() as s:
        upload = s.get(Upload, upload_id) if upload_id.isalnum() else None
        if upload is None:
            raise NotFound(f"no upload {upload_id!r}")
        row = s.get(SessionRow, upload.session_id)
        if row is None or not principal.may_access(row.device_id):
            raise Forbidden("this upload belongs to another device")
        if upload.state in (UploadState.FAILED, UploadState.TERMINATED):
            raise Gone(f"upload {upload_id} {upload.state}: {upload.error or 'start again'}")
        return upload


@router.head("/{upload_id}", summary="the upload's offset")
def head_upload(
    upload_id: str,
    principal: Principal = Depends(authenticate),
    ctx: ServerContext = Depends(get_context),
) -> Response:
    upload = _load(ctx, principal, upload_id)
    return Response(
        status_code=200,
        headers={
            **TUS_HEADERS,
            "Upload-Offset": str(upload.offset),
            "Upload-Length": str(upload.length),
            "Cache-Control": "no-store",
        },
    )


@router.delete("/{upload_id}", status_code=204, summary="terminate an upload")
def delete_upload(
    upload_id: str,
    tus_resumable: str | None = TUS_RESUMABLE,
    principal: Principal = Depends(authenticate),
    ctx: ServerContext = Depends(get_context),
) -> Response:
    """Drops the bytes of an unfinished upload; an accepted file stays accepted."""
    _check_version(tus_resumable)
    upload = _load(ctx, principal, upload_id)
    with ctx.catalog.session() as s:
        s.get(Upload, upload.id).state = UploadState.TERMINATED
    ctx.root.upload_part(upload.id).unlink(missing_ok=True)
    ctx.live.pop(upload.id, None)
    return Response(status_code=204, headers=TUS_HEADERS)


@router.patch(
    "/{upload_id}",
    status_code=204,
    summary="append bytes at Upload-Offset",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/offset+octet-stream": {"schema": {"type": "string"}}},
        }
    },
)
async def patch_upload(
    upload_id: str,
    request: Request,
    upload_offset: int = Header(..., ge=0, le=INT64_MAX),
    content_type: str | None = Header(None),
    upload_checksum: str | None = Header(None, description="<algorithm> <base64 digest>"),
    tus_resumable: str | None = TUS_RESUMABLE,
    principal: Principal = Depends(authenticate),
    ctx: ServerContext = Depends(get_context),
) -> Response:
    _check_version(tus_resumable)
    if content_type != "application/offset+octet-stream":
        return _error(415, "Content-Type must be application/offset+octet-stream")
    checksum = _parse_checksum(upload_checksum)
    await anyio.to_thread.run_sync(_load, ctx, principal, upload_id)  # 4xx before any state
    live = ctx.live.setdefault(upload_id, Live())
    async with live.lock:
        upload = await anyio.to_thread.run_sync(_load, ctx, principal, upload_id)
        if upload.state == UploadState.DONE:
            return _offset_response(upload.length)  # already complete: nothing to write
        if upload_offset != upload.offset:
            raise Conflict(f"Upload-Offset {upload_offset} but the upload is at {upload.offset}")
        offset = await _receive(ctx, request, upload, live, checksum)
        if offset == upload.length:
            await _finish(ctx, upload, live)
    return _offset_response(offset)


def _offset_response(offset: int) -> Response:
    return Response(status_code=204, headers={**TUS_HEADERS, "Upload-Offset": str(offset)})


def _error(status: int, message: str) -> Response:
    return Response(
        content=f'{{"detail": "{message}"}}',
        status_code=status,
        media_type="application/json",
        headers=TUS_HEADERS,
    )


def _parse_checksum(header: str | None) -> tuple[str, bytes] | None:
    if header is None:
        return None
    algo, _, digest = header.strip().partition(" ")
    if algo not in CHECKSUMS:
        raise BadInput(f"checksum algorithm {algo!r} not supported ({', '.join(CHECKSUMS)})")
    try:
        return algo, base64.b64decode(digest, validate=True)
    except binascii.Error as exc:
        raise BadInput("Upload-Checksum digest is not base64") from exc


class _Sink:
    """Writes a PATCH body to the part file from a worker thread, hashing as it goes."""

    def __init__(self, path, start: int, length: int, sha, checksum) -> None:
        self.f = open(path, "r+b")
        self.f.truncate(start)  # bytes past the acknowledged offset were never confirmed
        self.f.seek(start)
        self.start, self.pos, self.length = start, start, length
        self.sha = sha
        self.chunk_hash = CHECKSUMS[checksum[0]]() if checksum else None

    def write(self, chunks: list[bytes]) -> None:
        for data in chunks:
            self.f.write(data)
            self.sha.update(data)
            if self.chunk_hash is not None:
                self.chunk_hash.update(data)
            self.pos += len(data)
        self.f.flush()
        # Start writeback now and drop what is already on disk from the page cache: the
        # fsync at the end of the PATCH then finds little left to do, and a GB-sized upload
        # does not fill the cache (that cost 3.4 ms/MB of system time; now ~1, see
        # docs/benchmarks.md). The bytes stay durable only after the fsync.
        if hasattr(os, "posix_fadvise"):  # not on macOS
            os.posix_fadvise(self.f.fileno(), 0, 0, os.POSIX_FADV_DONTNEED)

    def commit(self) -> None:
        self.f.flush()
        os.fsync(self.f.fileno())
        self.f.close()

    def rollback(self) -> None:
        self.f.truncate(self.start)
        self.commit()


async def _receive(ctx: ServerContext, request: Request, upload: Upload, live: Live, checksum):
    sha = await anyio.to_thread.run_sync(_hasher_at, ctx, upload, live)
    sink = _Sink(ctx.root.upload_part(upload.id), upload.offset, upload.length, sha, checksum)
    try:
        complete = await _drain(request, sink, upload.length)
    except BaseException as exc:
        await anyio.to_thread.run_sync(sink.rollback)
        if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
            raise InsufficientStorage("the server's data disk is full; try again later") from exc
        raise
    if not complete:
        log.info("upload %s: client went away at %d", upload.id, sink.pos)
    bad_sum = checksum is not None and (not complete or sink.chunk_hash.digest() != checksum[1])
    if bad_sum:
        # A cut-short body cannot be checked against its checksum: drop it.
        await anyio.to_thread.run_sync(sink.rollback)
        if complete:
            raise ChecksumMismatch(f"Upload-Checksum ({checksum[0]}) does not match the bytes")
        return upload.offset
    await anyio.to_thread.run_sync(sink.commit)
    await anyio.to_thread.run_sync(_store_offset, ctx, upload.id, sink.pos)
    live.sha, live.sha_offset = sha, sink.pos
    return sink.pos


async def _drain(request: Request, sink: _Sink, length: int) -> bool:
    """Write the body through `sink`; False if the client went away before its end.

    One block is written (in a worker thread) while the next one is being received.
    """
    chunks: list[bytes] = []
    buffered, received = 0, sink.pos
    writing: asyncio.Future | None = None
    complete = True
    try:
        async for chunk in request.stream():
            received += len(chunk)
            if received > length:
                raise TooLarge(f"the body runs past Upload-Length {length}")
            chunks.append(chunk)
            buffered += len(chunk)
            if buffered >= WRITE_BLOCK:
                if writing is not None:
                    await writing
                writing = asyncio.ensure_future(anyio.to_thread.run_sync(sink.write, chunks))
                chunks, buffered = [], 0
    except ClientDisconnect:
        complete = False
    finally:
        if writing is not None:
            await writing
    await anyio.to_thread.run_sync(sink.write, chunks)
    return complete


def _hasher_at(ctx: ServerContext, upload: Upload, live: Live):
    """A SHA-256 of the first `upload.offset` bytes: the running one, or re-read."""
    if live.sha is not None and live.sha_offset == upload.offset:
        return live.sha.copy()
    sha = hashlib.sha256()
    with open(ctx.root.upload_part(upload.id), "rb") as f:
        remaining = upload.offset
        while remaining > 0 and (block := f.read(min(remaining, WRITE_BLOCK))):
            sha.update(block)
            remaining -= len(block)
    return sha


def _store_offset(ctx: ServerContext, upload_id: str, offset: int) -> None:
    with ctx.catalog.session() as s:
        u = s.get(Upload, upload_id)
        u.offset, u.updated_at = offset, now()


async def _finish(ctx: ServerContext, upload: Upload, live: Live) -> None:
    part = ctx.root.upload_part(upload.id)
    digest = live.sha.hexdigest()
    accept = accept_segment if upload.kind == FileKind.SEGMENT else accept_gopro
    try:
        await anyio.to_thread.run_sync(
            accept, ctx.catalog, ctx.root, upload.session_id, upload.name, part, digest, ctx.queue
        )
    except ServiceError as exc:
        await anyio.to_thread.run_sync(_fail, ctx, upload.id, exc.message)
        raise
    await anyio.to_thread.run_sync(_mark_done, ctx, upload.id)
    ctx.live.pop(upload.id, None)


def _fail(ctx: ServerContext, upload_id: str, reason: str) -> None:
    with ctx.catalog.session() as s:
        u = s.get(Upload, upload_id)
        u.state, u.error = UploadState.FAILED, reason
    ctx.root.upload_part(upload_id).unlink(missing_ok=True)
    ctx.live.pop(upload_id, None)
    log.info("upload %s rejected: %s", upload_id, reason)


def _mark_done(ctx: ServerContext, upload_id: str) -> None:
    with ctx.catalog.session() as s:
        u = s.get(Upload, upload_id)
        u.state, u.updated_at = UploadState.DONE, now()


def expire_stale_uploads(ctx: ServerContext, max_age_s: float) -> int:
    """Drop unfinished uploads untouched for `max_age_s` (their clients start again)."""
    cutoff = now() - max_age_s
    with ctx.catalog.session() as s:
        stale = s.scalars(
            select(Upload).where(Upload.state == UploadState.OPEN, Upload.updated_at < cutoff)
        ).all()
        for u in stale:
            u.state, u.error = UploadState.TERMINATED, "expired: no bytes for too long"
            ctx.root.upload_part(u.id).unlink(missing_ok=True)
    if stale:
        log.info("%d unfinished uploads expired", len(stale))
    return len(stale)
