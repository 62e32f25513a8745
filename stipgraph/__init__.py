"""stipgraph: pedestrian crossing-intent prediction with spatiotemporal graphs."""

__version__ = "0.1.0"
