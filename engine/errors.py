"""Exceptions that carry a message meant for the user.

Anything the user can get wrong (a setup file, an image, an option) raises
:class:`InputError` with a one-line message that names the thing and the
problem; the command line prints it and exits with status 2, the service
answers 4xx with it.
"""


class PeriscopeError(Exception):
    """Base class of the errors periscope raises on purpose."""


class InputError(PeriscopeError, ValueError):
    """Bad input from the user: a setup, a capture, an option."""


class SetupError(InputError):
    """A setup file or preset that fails validation."""


class LimitError(InputError):
    """An input over a configured size limit, found before it is decoded.

    ``limit`` says which: ``"pixels"`` (an image, sensor or array, from its
    header, before any pixel data is decoded), ``"mesh_bytes"`` (a mesh
    file's size) or ``"triangles"`` (a mesh's vertices or triangles, counted
    while it is read, before they are built). The service answers it with
    ``413`` rather than ``422``, as it does a body over the byte limit.
    """

    def __init__(self, message: str, *, limit: str = "pixels") -> None:
        super().__init__(message)
        self.limit = limit


class IsolationError(PeriscopeError):
    """The isolated decoder process could not be confined (its memory limit).

    Not the input's fault: nothing is decoded without the limits, and the
    service answers ``500``.
    """


class StoppedError(PeriscopeError):
    """Work given up on by request (a deadline passed, the client went away)."""
