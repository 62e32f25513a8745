"""The synthetic dataset generator: seeded road scenes written as JAAD, STIP or PIE roots (`generate`)."""

from stipgraph.datasets.synth.generate import FORMATS, REPORT_NAME, generate, read_report

__all__ = ["FORMATS", "REPORT_NAME", "generate", "read_report"]
