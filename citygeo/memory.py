"""Peak memory as the stages record it (``tiles.json``'s ``peak_rss_mb``, ``render.json``'s and ``index.json``'s
``peak_memory_mb``)."""

from __future__ import annotations

import resource


def peak_memory_mb() -> float:
    """The peak resident memory in MiB of this process or of its largest finished child (Linux reports KiB),
    to 0.1 MiB."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return round(max(own, children) / 1024, 1)


__all__ = ["peak_memory_mb"]
