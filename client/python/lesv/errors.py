"""Exceptions: every failed call raises a :class:`LesvError` carrying the gRPC code and
the server's sentence saying what to fix; the common codes have their own subclasses."""

from __future__ import annotations

from typing import Dict, Optional, Type

import grpc


class LesvError(Exception):
    """A call the server (or the transport) refused.

    ``code`` is the :class:`grpc.StatusCode`, ``details`` the server's message.
    """

    def __init__(self, code: grpc.StatusCode, details: str, method: Optional[str] = None):
        self.code = code
        self.details = details
        self.method = method
        where = f"{method}: " if method else ""
        super().__init__(f"{where}{code.name}: {details}")


class NotFound(LesvError):
    """No such scene or job."""


class InvalidArgument(LesvError):
    """A malformed request: bad shapes, NaN, an empty query, a wrong dimension."""


class FailedPrecondition(LesvError):
    """The request cannot be served as asked (e.g. a text query against a scene whose
    embedding space is not the server's text tower's)."""


class ResourceExhausted(LesvError):
    """Over one of the server's limits (points, pairs, answer size, concurrent calls)."""


class Unavailable(LesvError):
    """The server is unreachable or shutting down."""


class DataLoss(LesvError):
    """A stored shard failed its checksum; the scene is withdrawn until repaired."""


class Unauthenticated(LesvError):
    """No valid bearer token."""


class DeadlineExceeded(LesvError):
    """The call ran past its timeout."""


_BY_CODE: Dict[grpc.StatusCode, Type[LesvError]] = {
    grpc.StatusCode.NOT_FOUND: NotFound,
    grpc.StatusCode.INVALID_ARGUMENT: InvalidArgument,
    grpc.StatusCode.FAILED_PRECONDITION: FailedPrecondition,
    grpc.StatusCode.RESOURCE_EXHAUSTED: ResourceExhausted,
    grpc.StatusCode.UNAVAILABLE: Unavailable,
    grpc.StatusCode.DATA_LOSS: DataLoss,
    grpc.StatusCode.UNAUTHENTICATED: Unauthenticated,
    grpc.StatusCode.DEADLINE_EXCEEDED: DeadlineExceeded,
}


def from_rpc_error(error: grpc.RpcError, method: Optional[str] = None) -> LesvError:
    """The :class:`LesvError` subclass for a grpc error."""
    code = error.code() if hasattr(error, "code") else grpc.StatusCode.UNKNOWN
    details = error.details() if hasattr(error, "details") else str(error)
    return _BY_CODE.get(code, LesvError)(code, details or "", method)
