"""Errors the services raise; the API turns each into its HTTP status with the message."""

from __future__ import annotations


class ServiceError(Exception):
    status = 400

    def __init__(self, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.headers = headers or {}


class BadInput(ServiceError):
    status = 400


class Unauthorized(ServiceError):
    status = 401  # no token, or not a valid one


class Forbidden(ServiceError):
    status = 403


class NotFound(ServiceError):
    status = 404


class Conflict(ServiceError):
    status = 409


class Gone(ServiceError):
    status = 410


class VersionMismatch(ServiceError):
    status = 412  # tus: unsupported Tus-Resumable


class TooLarge(ServiceError):
    status = 413


class Unprocessable(ServiceError):
    status = 422


class ChecksumMismatch(ServiceError):
    status = 460  # tus checksum extension


class InsufficientStorage(ServiceError):
    status = 507  # the data disk is full: the client keeps its bytes and retries later
