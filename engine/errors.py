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
    """A capture over a configured size limit (pixels of an image or sensor).

    Raised from the header, before any pixel data is decoded; the service
    answers it with ``413`` rather than ``422``, as it does a body over the
    byte limit.
    """
