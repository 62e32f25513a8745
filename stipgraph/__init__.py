"""stipgraph: pedestrian crossing-intent prediction with spatiotemporal graphs.

`import stipgraph` loads nothing heavy; `stipgraph.OnlinePredictor` (and `Pedestrian`, `FrameObject`,
`Prediction`) import `stipgraph.online`, and with it torch, on first use.
"""

from typing import Any

from stipgraph.version import __version__

ONLINE_NAMES = ("OnlinePredictor", "Pedestrian", "FrameObject", "Prediction")
__all__ = ["FrameObject", "OnlinePredictor", "Pedestrian", "Prediction", "__version__"]


def __getattr__(name: str) -> Any:
    if name in ONLINE_NAMES:
        import stipgraph.online

        return getattr(stipgraph.online, name)
    raise AttributeError(f"module 'stipgraph' has no attribute {name!r}")
