"""Sample datasets for a machine without one: the bundled JAAD annotations, or a small synthetic
STIP or PIE root in the real on-disk format (`datasets.synth`), under a working folder."""

from __future__ import annotations

import tarfile
from importlib import resources
from pathlib import Path

from stipgraph.datasets.synth import REPORT_NAME, generate

BUNDLED_ARCHIVE = "jaad_demo.tar.gz"
BUNDLED_FOLDER = "jaad_demo"
SYNTHETIC_VIDEOS = 8
"""Videos of a synthetic sample root: enough for train, val and test sequences of every format."""


def unpack_bundled_jaad(out: Path) -> Path:
    """Unpack the bundled JAAD annotations (the 206 videos of the default train and val splits) under `out`."""
    root = Path(out) / BUNDLED_FOLDER
    if (root / "split_ids" / "default" / "train.txt").exists():
        return root
    Path(out).mkdir(parents=True, exist_ok=True)
    with resources.as_file(resources.files("stipgraph.data") / BUNDLED_ARCHIVE) as archive:
        with tarfile.open(archive, "r:gz") as bundle:
            bundle.extractall(out, filter="data")
    return root


def sample_root(dataset: str, out: Path) -> tuple[Path, str]:
    """A dataset root to extract when none is given, and one line saying what it is.

    jaad: the bundled real annotations; stip and pie: a synthetic root of SYNTHETIC_VIDEOS videos,
    generated once under `out` and reused by later calls.
    """
    if dataset == "jaad":
        root = unpack_bundled_jaad(out)
        return root, (f"no ROOT given: using the JAAD 2.0 annotations bundled with stipgraph (the 206 default "
                      f"train and val videos, no clips) unpacked at {root}; for the full dataset pass ROOT=DIR "
                      "(make) or --root DIR, a clone of the JAAD repository")
    root = Path(out) / f"synthetic_{dataset}"
    if not (root / REPORT_NAME).exists():
        generate(dataset, root, videos=SYNTHETIC_VIDEOS, overwrite=True)
    name = dataset.upper()
    return root, (f"no ROOT given: this is a SYNTHETIC {name} dataset ({SYNTHETIC_VIDEOS} generated videos in the "
                  f"real {name} format) at {root}, not real data; for the real {name} pass ROOT=DIR (make) or "
                  "--root DIR, the folder of your download")
