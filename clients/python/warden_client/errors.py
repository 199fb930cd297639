"""Warden's error codes as Python exceptions.

Every REST error body (``{"error": {"code", "message"}}``) and every gRPC status becomes one of
these, carrying the server's message unchanged.
"""
from __future__ import annotations

from typing import Optional

import grpc


class WardenError(Exception):
    """A call Warden refused or could not answer."""

    #: Warden's error code (``invalid_argument``, ``not_found``, …).
    code: str = "unknown"

    def __init__(self, message: str, *, status: Optional[int] = None, request_id: Optional[str] = None):
        super().__init__(message)
        self.message = message
        #: The HTTP status (REST calls) or None (gRPC calls).
        self.status = status
        #: The server's ``x-request-id``, to find the call in its log.
        self.request_id = request_id

    def __str__(self) -> str:
        return f"{self.code}: {self.message}"


class InvalidArgument(WardenError):
    """Bad input: the message names the record, field and what was expected."""
    code = "invalid_argument"


class Unauthenticated(WardenError):
    """No token, or one the server does not know (or revoked)."""
    code = "unauthenticated"


class PermissionDenied(WardenError):
    """The token lacks the scope the call needs."""
    code = "permission_denied"


class NotFound(WardenError):
    """No such dataset, job, policy or alias."""
    code = "not_found"


class Conflict(WardenError):
    """The call contradicts what is stored (e.g. the same transitions with other metadata)."""
    code = "conflict"


class PayloadTooLarge(InvalidArgument):
    """An upload beyond ``datasets.max_upload_bytes``."""
    code = "payload_too_large"


class UnsupportedMediaType(InvalidArgument):
    """An upload that is not an MCAP file."""
    code = "unsupported_media_type"


class ResourceExhausted(WardenError):
    """A limit was reached (concurrent calls, batch size, stream length); retry later or smaller."""
    code = "resource_exhausted"


class DeadlineExceeded(WardenError):
    """The call (or an idle stream) ran out of time."""
    code = "deadline_exceeded"


class Unavailable(WardenError):
    """The server is not reachable or not ready."""
    code = "unavailable"


class Internal(WardenError):
    """A server fault; the message and request id are for its operator."""
    code = "internal"


_BY_CODE = {
    cls.code: cls
    for cls in (InvalidArgument, Unauthenticated, PermissionDenied, NotFound, Conflict, PayloadTooLarge,
                UnsupportedMediaType, ResourceExhausted, DeadlineExceeded, Unavailable, Internal)
}

_BY_GRPC = {
    grpc.StatusCode.INVALID_ARGUMENT: InvalidArgument,
    grpc.StatusCode.OUT_OF_RANGE: InvalidArgument,
    grpc.StatusCode.UNAUTHENTICATED: Unauthenticated,
    grpc.StatusCode.PERMISSION_DENIED: PermissionDenied,
    grpc.StatusCode.NOT_FOUND: NotFound,
    grpc.StatusCode.FAILED_PRECONDITION: Conflict,
    grpc.StatusCode.ALREADY_EXISTS: Conflict,
    grpc.StatusCode.RESOURCE_EXHAUSTED: ResourceExhausted,
    grpc.StatusCode.DEADLINE_EXCEEDED: DeadlineExceeded,
    grpc.StatusCode.UNAVAILABLE: Unavailable,
}


def from_rest(status: int, code: Optional[str], message: str, request_id: Optional[str] = None) -> WardenError:
    """The exception for a REST error reply."""
    cls = _BY_CODE.get(code or "")
    if cls is None:
        cls = {400: InvalidArgument, 401: Unauthenticated, 403: PermissionDenied, 404: NotFound, 409: Conflict,
               413: PayloadTooLarge, 415: UnsupportedMediaType, 429: ResourceExhausted,
               503: Unavailable}.get(status, Internal)
    return cls(message, status=status, request_id=request_id)


def from_grpc(err: grpc.RpcError) -> WardenError:
    """The exception for a failed gRPC call."""
    code = err.code() if hasattr(err, "code") else None
    details = err.details() if hasattr(err, "details") else str(err)
    request_id = None
    if hasattr(err, "trailing_metadata"):
        for key, value in err.trailing_metadata() or ():
            if key == "x-request-id":
                request_id = value
    return _BY_GRPC.get(code, Internal)(details or str(code), request_id=request_id)
