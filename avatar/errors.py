"""Typed errors of the toolkit.

Every error a user can cause or meet derives from :class:`AvatarError`. Each message says what
was wrong and what to do; the CLI prints it on one line and exits with :attr:`exit_code`.
"""

from __future__ import annotations


class AvatarError(Exception):
    """Base class of every error the toolkit raises on purpose."""

    exit_code: int = 1


class InputError(AvatarError):
    """The input photo cannot be used."""

    exit_code = 2


class ImageNotFoundError(InputError):
    """The photo path does not exist or is not a file."""


class NotAnImageError(InputError):
    """The file is not an image in a supported format."""


class CorruptImageError(InputError):
    """The file claims an image format but cannot be decoded (truncated, zero bytes, damaged)."""


class ImageTooSmallError(InputError):
    """The image has too few pixels to hold a person."""


class ImageTooLargeError(InputError):
    """The image has more pixels than the configured limit (decompression-bomb guard)."""


class DetectionError(AvatarError):
    """Nothing usable was detected in the photo."""

    exit_code = 3


class NoPersonError(DetectionError):
    """No person was found in the photo."""


class PersonIndexError(DetectionError):
    """``--person N`` names a person that was not detected."""


class FitError(AvatarError):
    """An optimisation diverged or produced non-finite values."""

    exit_code = 4


class MeshError(AvatarError):
    """A mesh failed a required check (empty, non-finite, not watertight)."""

    exit_code = 4


class BodyNetworkError(AvatarError):
    """The body network gave no usable surface."""

    exit_code = 4


class OutputError(AvatarError):
    """The output cannot be written."""

    exit_code = 5


class OutputExistsError(OutputError):
    """The output file exists and ``--force`` was not given."""


class OutputNotWritableError(OutputError):
    """The output folder cannot be created or written."""


class RenderError(AvatarError):
    """The headless renderer could not start or failed."""

    exit_code = 6


class DependencyError(AvatarError):
    """A required dependency is missing or broken."""

    exit_code = 7


class ConfigError(AvatarError):
    """A configuration value is invalid."""

    exit_code = 2
