"""avatar: one photo of a person -> a watertight, rigged, textured 3D avatar.

Importing the package is cheap: stages load their models on first use.

    >>> import avatar
    >>> result = avatar.build("portrait.jpg", "out/")      # doctest: +SKIP
"""

from __future__ import annotations

__version__ = "0.1.0"
__all__ = ["build", "__version__"]


def build(*args, **kwargs):
    """See :func:`avatar.pipeline.build`."""
    from avatar.pipeline import build as _build

    return _build(*args, **kwargs)
