"""``activemocap fuse``: the demo command, its JSON and its errors."""

from __future__ import annotations

import json

from activemocap.cli import main


def test_fuse_prints_errors_and_writes_json(tmp_path, capsys):
    out = tmp_path / "fuse.json"
    assert main(["fuse", "--frames", "6", "--seed", "1", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "fused" in text and "single-frame lift" in text and "back-projection" in text
    doc = json.loads(out.read_text())
    assert doc["frames"] == 6 and doc["views"] == "orbit" and doc["motion"] == "walk"
    for key in ("fused", "lift", "backprojection", "fused_pelvis_aligned", "lift_pelvis_aligned"):
        assert 0.0 < doc["errors_m"][key] < 2.0
    assert [p.name for p in tmp_path.iterdir()] == ["fuse.json"]


def test_fuse_fixed_views(capsys):
    assert main(["fuse", "--frames", "4", "--views", "fixed"]) == 0
    assert "views fixed" in capsys.readouterr().out


def test_fuse_bad_arguments_exit_2(capsys, tmp_path):
    assert main(["fuse", "--frames", "0"]) == 2
    assert "--frames" in capsys.readouterr().err
    assert main(["fuse", "--motion", str(tmp_path / "nope.bvh"), "--frames", "4"]) == 2
    assert "nope.bvh" in capsys.readouterr().err
    assert main(["fuse", "--motion", "moonwalk", "--frames", "4"]) == 2
