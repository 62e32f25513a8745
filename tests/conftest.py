"""Shared fixtures: the real JAAD annotations (the package's bundled copy), a small copy of nine of
its videos, a tiny cache. Nothing here reads outside the repository and the temporary folders."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Callable, Sequence

import pytest

from stipgraph.datasets.jaad import annotation_path

os.environ["STIPGRAPH_OFFLINE"] = "1"  # tests never reach the network: weights are never fetched

SMALL_TRAIN = ("video_0012", "video_0157", "video_0198", "video_0325", "video_0335", "video_0342")
SMALL_VAL = ("video_0073", "video_0181", "video_0263")
TEST_VIDEO = SMALL_VAL[2]
"""The test-split video of `split_cache`."""
"""Short videos, each with a behaviour track long enough for a 30+30 window and for the
benchmark (cut length >= 76); together they hold crossing, non-crossing and irrelevant
tracks, bystanders, group boxes and occlusion."""

ANNOTATION_KINDS = ("annotations", "attributes", "traffic", "vehicle", "appearance")


def copy_jaad_videos(
    source: Path, dest: Path, train: Sequence[str] = (), val: Sequence[str] = (), unsplit: Sequence[str] = ()
) -> Path:
    """A JAAD root at `dest` with the four annotation files of the given videos and split files
    listing `train` and `val` (videos in `unsplit` are copied but in no split)."""
    for video_id in (*train, *val, *unsplit):
        for kind in ANNOTATION_KINDS:
            target = annotation_path(dest, kind, video_id)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(annotation_path(source, kind, video_id), target)
    splits = dest / "split_ids" / "default"
    splits.mkdir(parents=True, exist_ok=True)
    for name, videos in (("train", train), ("val", val)):
        (splits / f"{name}.txt").write_text("".join(f"{v}\n" for v in videos), encoding="utf-8")
    return dest


@pytest.fixture()
def hub_dir(tmp_path):
    """A fresh, empty torch hub folder for one test (where weights are looked for and downloaded to)."""
    import torch

    before = torch.hub.get_dir()
    torch.hub.set_dir(str(tmp_path / "hub"))
    yield tmp_path / "hub"
    torch.hub.set_dir(before)


@pytest.fixture(scope="session")
def jaad_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The real JAAD 2.0 annotations of the 206 default train and val videos, unpacked once per
    session from the archive the package bundles (`stipgraph/data/jaad_demo.tar.gz`); read-only."""
    from stipgraph.sample_data import unpack_bundled_jaad

    return unpack_bundled_jaad(tmp_path_factory.mktemp("bundled_jaad"))


@pytest.fixture(scope="session")
def make_jaad_root(jaad_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """Factory: `make_jaad_root(train=[...], val=[...], unsplit=[...])` -> a fresh JAAD root copy."""

    def make(train: Sequence[str] = (), val: Sequence[str] = (), unsplit: Sequence[str] = ()) -> Path:
        return copy_jaad_videos(jaad_root, tmp_path_factory.mktemp("jaad"), train, val, unsplit)

    return make


@pytest.fixture(scope="session")
def small_jaad_root(make_jaad_root: Callable[..., Path]) -> Path:
    """Six train and three val real JAAD videos (`SMALL_TRAIN`, `SMALL_VAL`); treat as read-only."""
    return make_jaad_root(train=SMALL_TRAIN, val=SMALL_VAL)


@pytest.fixture(scope="session")
def tiny_cache(small_jaad_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A geometry cache of `small_jaad_root` written through `run_features`; treat as read-only."""
    from stipgraph.extract.config import FeaturesConfig
    from stipgraph.extract.run import run_features

    out = tmp_path_factory.mktemp("tiny_cache") / "jaad.h5"
    return run_features(FeaturesConfig(dataset="jaad", root=small_jaad_root, out=out, progress=False))


@pytest.fixture(scope="session")
def split_cache(make_jaad_root: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A geometry cache whose index has train, val and test (`TEST_VIDEO`) videos; treat as read-only."""
    from stipgraph.extract.config import FeaturesConfig
    from stipgraph.extract.run import run_features

    root = make_jaad_root(train=SMALL_TRAIN, val=SMALL_VAL[:2], unsplit=[TEST_VIDEO])
    (root / "split_ids" / "default" / "test.txt").write_text(f"{TEST_VIDEO}\n")
    return run_features(FeaturesConfig(dataset="jaad", root=root, out=tmp_path_factory.mktemp("cv") / "c.h5",
                                       progress=False))
