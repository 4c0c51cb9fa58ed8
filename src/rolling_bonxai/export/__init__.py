"""Ways to look at the map: a live Foxglove view, MCAP recordings and pictures.

* :mod:`.foxglove`: :class:`LiveView`, a Foxglove WebSocket server and/or MCAP recorder fed
  from a server core (``viz`` extra: foxglove-sdk).
* :mod:`.foxglove_messages`: the Foxglove messages built from the server's outputs.
* :mod:`.endpoint`: the ``HOST:PORT`` of ``--foxglove``.
* :mod:`.pictures`: top-down map and run plots as PNG files (``plot`` extra: matplotlib).

The optional packages are imported only when used.
"""

from __future__ import annotations

from rolling_bonxai.export.endpoint import DEFAULT_ENDPOINT, parse_endpoint, with_default_endpoint
from rolling_bonxai.export.foxglove import LiveView, ViewRates, ViewStats
from rolling_bonxai.export.pictures import draw_run_plots, draw_store_map

__all__ = [
    "DEFAULT_ENDPOINT",
    "LiveView",
    "ViewRates",
    "ViewStats",
    "draw_run_plots",
    "draw_store_map",
    "parse_endpoint",
    "with_default_endpoint",
]
