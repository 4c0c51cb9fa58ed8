"""The metadata a chunk's ``.timestamp`` file holds (C §8.1), as a pure value.

Policies in :mod:`rolling_bonxai.chunks` read it; :mod:`rolling_bonxai.storage` reads and
writes the file. No I/O and no clock calls here: "now" is always passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ChunkTimestamp"]


@dataclass(frozen=True, slots=True)
class ChunkTimestamp:
    """When a chunk was created, last modified and last accessed, and how often it was read.

    Attributes:
        creation_ns: Wall-clock time of the first save, ns since the Unix epoch.
        modified_ns: Wall-clock time of the latest save, ns since the Unix epoch.
        accessed_ns: Wall-clock time of the latest load, ns since the Unix epoch.
        count: Number of loads recorded (the C++ backend's ``count``).
    """

    creation_ns: int
    modified_ns: int
    accessed_ns: int
    count: int

    def age_s(self, now_ns: int) -> float:
        """Seconds since the last modification.

        Args:
            now_ns: Current wall-clock time, ns since the Unix epoch.

        Returns:
            ``(now_ns - modified_ns) / 1e9``; negative if ``now_ns`` precedes the modification.
        """
        return (now_ns - self.modified_ns) / 1e9
