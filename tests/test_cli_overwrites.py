"""Commands outside stage two never write over their own inputs or a run's own files either: merge-cache
over a shard or its index, predict over the clip or annotations it reads or a file of the run; one line,
exit code 2, before any work, every file as it was. The commands name every file of a run folder."""

from __future__ import annotations

import shutil

from click.testing import CliRunner, Result

from stipgraph.cache.schema import index_path
from stipgraph.cli import main
from stipgraph.commands.common import RUN_FILE_NAMES


def invoke(*args: object) -> Result:
    return CliRunner().invoke(main, [str(a) for a in args])


def one_line(result: Result, needle: str) -> None:
    assert result.exit_code == 2, (result.output, result.exception)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], result.stderr


def test_merge_cache_never_writes_over_a_shard(tiny_cache, tmp_path):
    shard = tmp_path / "shard.h5"
    shutil.copyfile(tiny_cache, shard)
    shutil.copyfile(index_path(tiny_cache), index_path(shard))
    before = shard.read_bytes(), index_path(shard).read_bytes()
    one_line(invoke("merge-cache", "--out", shard, shard), "is an input of this command")
    assert (shard.read_bytes(), index_path(shard).read_bytes()) == before


def test_predict_never_writes_over_its_clip_or_the_run(tmp_path):
    clip, annotations, run = tmp_path / "clip.mp4", tmp_path / "clip.xml", tmp_path / "run"
    clip.write_bytes(b"video")
    annotations.write_text("<annotations/>")
    run.mkdir()
    (run / "config.json").write_text("{}")
    one_line(invoke("predict", "--annotations", annotations, "--clip", clip, "--checkpoint", run, "--out", clip),
             "is an input of this command")
    one_line(invoke("predict", "--annotations", annotations, "--clip", clip, "--checkpoint", run,
                    "--out", run / "model.pt"), "is a file of a run")
    assert clip.read_bytes() == b"video" and (run / "config.json").read_text() == "{}"


def test_the_commands_know_every_file_of_a_run_folder():
    from stipgraph.graphmodel.training import run_replace, rundir

    assert set(RUN_FILE_NAMES) == set(rundir.RUN_FILES) | {run_replace.REPLACED_DIR}
