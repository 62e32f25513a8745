"""The MOTChallenge tracks reader: a tracker's `frame,id,x,y,w,h,conf,...` lines -> person tracks (and objects with
a class column), frames from 1, boxes clipped; one-line refusals naming the line."""

from __future__ import annotations

import numpy as np
import pytest

from stipgraph.datasets.mot import read_mot_tracks
from stipgraph.errors import InputError


def write(tmp_path, text, name="tracks.txt"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_tracker_output_becomes_pedestrian_tracks(tmp_path):
    path = write(tmp_path, "1,3,10,20,30,60,0.9,-1,-1,-1\n2,3,12,20,30,60,0.8,-1,-1,-1\n"
                           "1,7,300,100,40,90,0.7,-1,-1,-1\n4,3,16.5,21,30,60,0.9,-1,-1,-1\n\n")
    video = read_mot_tracks(path, n_frames=5, width=320, height=180, fps=25.0)
    assert (video.video_id, video.n_frames, video.width, video.height, video.fps) == ("tracks", 5, 320, 180, 25.0)
    assert [t.track_id for t in video.tracks] == ["3", "7"] and not video.objects and not video.context
    first, second = video.tracks
    assert first.kind == "ped" and first.frames.tolist() == [0, 1, 3]  # frame 3 dropped: a gap, not a box
    np.testing.assert_allclose(first.boxes[2], [16.5, 21, 46.5, 81])
    np.testing.assert_allclose(second.boxes[0], [300, 100, 320, 180])  # clipped to the image
    assert video.clipped_boxes == 1 and not first.behaviour


def test_class_columns_pick_pedestrians_and_objects(tmp_path):
    mot = write(tmp_path, "1,1,10,20,30,60,1,1,1.0\n1,2,100,50,80,40,1,3,1.0\n1,3,150,50,10,10,1,9,1.0\n")
    video = read_mot_tracks(mot, 2, 320, 180, 30.0, classes="mot")
    assert [t.track_id for t in video.tracks] == ["1"]
    assert [(o.track_id, o.kind) for o in video.objects] == [("vehicle_2", "vehicle")]
    coco = write(tmp_path, "1,1,10,20,30,60,0.9,0\n1,2,100,50,80,40,0.9,2\n1,3,150,5,10,20,0.9,9\n", "coco.txt")
    video = read_mot_tracks(coco, 2, 320, 180, 30.0, classes="coco")
    assert [t.track_id for t in video.tracks] == ["1"]
    assert [o.kind for o in video.objects] == ["traffic_light", "vehicle"]


@pytest.mark.parametrize(("text", "needle"), [
    ("1,3,10,20\n", "line 1 has 4 columns"),
    ("1,3,10,20,30,60,1\nx,3,10,20,30,60,1\n", "line 2: the frame is 'x', not a number"),
    ("1,3,10,20,30,nan,1\n", "line 1: h is 'nan', not a finite number"),
    ("1.5,3,10,20,30,60,1\n", "line 1: the frame is 1.5, not a whole number"),
    ("0,3,10,20,30,60,1\n", "line 1: frame 0 is outside the clip's frames 1..5"),
    ("9,3,10,20,30,60,1\n", "frame 9 is outside the clip's frames 1..5"),
    ("1,3,10,20,-30,60,1\n", "line 1: box width -30 and height 60 must be positive"),
    ("1,3,10,20,30,60,1\n1,3,11,20,30,60,1\n", "line 2: track 3 has a second box in frame 1"),
    ("# only a comment\n", "holds no pedestrian boxes"),
])
def test_bad_lines_are_one_line_naming_the_line(tmp_path, text, needle):
    path = write(tmp_path, text)
    with pytest.raises(InputError, match="tracks.txt: ") as error:
        read_mot_tracks(path, 5, 320, 180, 30.0)
    assert needle in str(error.value) and "\n" not in str(error.value)


def test_a_missing_class_column_or_file(tmp_path):
    with pytest.raises(InputError, match="line 1 has no class column"):
        read_mot_tracks(write(tmp_path, "1,3,10,20,30,60,1\n"), 5, 320, 180, 30.0, classes="mot")
    with pytest.raises(InputError, match="tracks file not found"):
        read_mot_tracks(tmp_path / "none.txt", 5, 320, 180, 30.0)
    (tmp_path / "binary.txt").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(InputError, match="not a text file of tracks"):
        read_mot_tracks(tmp_path / "binary.txt", 5, 320, 180, 30.0)
