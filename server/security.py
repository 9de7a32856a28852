"""Bearer tokens: device tokens (own sessions only) and user tokens (everything).

A token reads `vtm_<id>_<secret>`; the catalog keeps only SHA-256 of the secret, found by
id and compared in constant time. The web pages carry the same token in an HttpOnly cookie.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from dataclasses import dataclass
from typing import Literal

from fastapi import Request
from pydantic import BaseModel

from server.catalog import Catalog, Token, now
from server.errors import Forbidden, Unauthorized
from shared.manifest import SAFE_NAME_PATTERN

COOKIE_NAME = "vitamin_token"
_TOKEN_RE = re.compile(r"^vtm_([a-z0-9]{16})_([A-Za-z0-9_-]{20,100})$")

TokenKind = Literal["device", "user"]


@dataclass(frozen=True)
class Principal:
    token_id: str
    kind: TokenKind
    name: str

    def may_access(self, device_id: str) -> bool:
        return self.kind == "user" or self.name == device_id

    @property
    def is_user(self) -> bool:
        return self.kind == "user"


def _digest(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def create_token(catalog: Catalog, kind: TokenKind, name: str) -> str:
    """Mint a token; the plain text is returned once and never stored."""
    if not re.fullmatch(SAFE_NAME_PATTERN, name):
        raise ValueError(f"not a valid {kind} name: {name!r} (letters, digits, _ and -)")
    token_id = secrets.token_hex(8)
    secret = secrets.token_urlsafe(32)
    with catalog.session() as s:
        s.add(Token(id=token_id, kind=kind, name=name, secret_sha256=_digest(secret)))
    return f"vtm_{token_id}_{secret}"


class TokenInfo(BaseModel):
    """What `token list` shows of a token: never its secret, which is not stored."""

    id: str
    kind: TokenKind
    name: str
    created_at: float
    revoked_at: float | None


def list_tokens(catalog: Catalog) -> list[TokenInfo]:
    with catalog.session() as s:
        rows = s.query(Token).order_by(Token.created_at).all()
        return [TokenInfo.model_validate(row, from_attributes=True) for row in rows]


def revoke_token(catalog: Catalog, token_id: str) -> TokenInfo:
    """Revoke by id (the part after `vtm_`); takes effect on the next request."""
    with catalog.session() as s:
        row = s.get(Token, token_id)
        if row is None:
            raise ValueError(f"no token with id {token_id!r} (`token list` shows them)")
        if row.revoked_at is None:
            row.revoked_at = now()
        return TokenInfo.model_validate(row, from_attributes=True)


def split_token(token: str) -> tuple[str, str] | None:
    """`vtm_<id>_<secret>` -> (id, secret); None when it is not a token. The secret may hold `_`."""
    m = _TOKEN_RE.match(token)
    return (m[1], m[2]) if m else None


def verify_token(catalog: Catalog, token: str) -> Principal | None:
    parts = split_token(token)
    if parts is None:
        return None
    token_id, secret = parts
    with catalog.session() as s:
        row = s.get(Token, token_id)
        if row is None or row.revoked_at is not None:
            return None
        if not hmac.compare_digest(row.secret_sha256, _digest(secret)):
            return None
        return Principal(row.id, row.kind, row.name)  # type: ignore[arg-type]


def token_from_request(request: Request) -> str | None:
    auth = request.headers.get("authorization")
    if auth:
        scheme, _, value = auth.partition(" ")
        return value.strip() if scheme.lower() == "bearer" else None
    return request.cookies.get(COOKIE_NAME)


def authenticate(request: Request) -> Principal:
    """FastAPI dependency: the caller, or 401 with the reason.

    Raised as a `ServiceError`, so the app's handler answers it like every other error
    (with `Tus-Resumable` on the upload routes)."""
    token = token_from_request(request)
    if not token:
        raise Unauthorized("missing bearer token (Authorization: Bearer vtm_...)", _challenge())
    principal = verify_token(request.app.state.catalog, token)
    if principal is None:
        raise Unauthorized("invalid or revoked token", _challenge())
    return principal


def _challenge() -> dict[str, str]:
    return {"WWW-Authenticate": 'Bearer realm="vitamin"'}


def require_user(principal: Principal) -> None:
    if not principal.is_user:
        raise Forbidden("this needs a user token; device tokens only upload sessions")
