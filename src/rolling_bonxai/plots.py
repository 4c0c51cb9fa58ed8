"""Pictures of a mapping run (PNG files), drawn with matplotlib, the ``plot`` extra.

matplotlib is imported only when a picture is drawn, with the non-interactive ``Agg``
backend; without it :func:`require_matplotlib` raises :class:`MissingExtraError` saying
what to install. The pictures themselves are drawn in :mod:`rolling_bonxai.export.pictures`.
"""

from __future__ import annotations

from typing import Any

from rolling_bonxai.errors import MissingExtraError

__all__ = ["MissingExtraError", "require_matplotlib"]


def require_matplotlib() -> Any:
    """Import ``matplotlib.pyplot`` with the ``Agg`` backend.

    Returns:
        The ``matplotlib.pyplot`` module.

    Raises:
        MissingExtraError: if matplotlib is not installed.
    """
    try:
        import matplotlib
    except ImportError as err:
        raise MissingExtraError(
            "matplotlib is not installed: install rolling-bonxai[plot] to draw pictures"
        ) from err
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
