"""``python -m rolling_bonxai``: the same as the ``rolling-bonxai`` command."""

from __future__ import annotations

import sys

from rolling_bonxai.cli import main

if __name__ == "__main__":
    sys.exit(main())
