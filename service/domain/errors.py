"""What can go wrong in the service's domain, independent of HTTP.

The jobs, the registry, uploads and inspection raise these; only
:mod:`service.api.errors` turns them into problem documents (and HTTP status codes).
Each carries a stable ``kind`` (the problem type's last segment) and a readable message.
"""

from __future__ import annotations


class DomainError(Exception):
    """Base class. ``kind``: a short stable name of the problem, e.g. ``queue-full``."""

    kind = "error"

    def __init__(self, message: str, *, kind: str | None = None, **extra):
        super().__init__(message)
        self.message = message
        if kind is not None:
            self.kind = kind
        self.extra = extra  # machine-readable details (e.g. the conflicting job's id)


class NotFound(DomainError):
    """No model, product or job with that id."""

    kind = "not-found"


class Conflict(DomainError):
    """The request clashes with the current state (a product's running job, a finished
    job asked to cancel)."""

    kind = "conflict"


class QueueFull(DomainError):
    """No room for another training job now; ``retry_after_s`` is the expected wait."""

    kind = "queue-full"

    def __init__(self, message: str, retry_after_s: int, **extra):
        super().__init__(message, **extra)
        self.retry_after_s = retry_after_s


class Busy(DomainError):
    """Every detection slot stayed busy for the wait budget; ``retry_after_s`` is the
    expected wait for one."""

    kind = "busy"

    def __init__(self, message: str, retry_after_s: int, **extra):
        super().__init__(message, **extra)
        self.retry_after_s = retry_after_s


class UnusableModel(DomainError):
    """The model exists but cannot be used (an unreadable directory, a detector that does
    not load)."""

    kind = "model-unusable"


class BadInput(DomainError):
    """Data the client sent is unusable (an image, a pose file, an archive, settings)."""

    kind = "invalid-input"


class UnsupportedMedia(DomainError):
    """Data of a type the service does not take (not a PNG/JPEG, not an archive)."""

    kind = "unsupported-media-type"


class TooLarge(DomainError):
    """Data larger than a configured limit."""

    kind = "payload-too-large"


class Unavailable(DomainError):
    """A backing service (the job engine's Redis) cannot be reached; try again later."""

    kind = "unavailable"

    def __init__(self, message: str, retry_after_s: int = 5, **extra):
        super().__init__(message, **extra)
        self.retry_after_s = retry_after_s
