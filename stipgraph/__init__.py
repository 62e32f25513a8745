"""stipgraph: pedestrian crossing-intent prediction with spatiotemporal graphs."""

from stipgraph.version import __version__

__all__ = ["__version__"]
