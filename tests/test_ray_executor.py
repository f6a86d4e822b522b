"""``eval flight --executor ray``: a local Ray on loopback runs the episodes and gives the results.json of the local run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

try:  # at collection: importing ray sets a variable of its own (RAY_CLIENT_MODE), which the suite's fixture checks
    import ray
except ImportError:
    ray = None

FLIGHT = ["eval", "flight", "--motion", "walk", "--policies", "active,random", "--seeds", "1", "--frames", "6",
          "--no-plots", "--no-progress"]


def _episodes(out) -> list[dict]:
    """The episodes of a results.json, less the one field that is the machine's (wall time)."""
    doc = json.loads((out / "results.json").read_text())
    assert doc["complete"] is True
    return [{k: v for k, v in e.items() if k != "wall_time_s"} for e in doc["episodes"]]


@pytest.mark.optional
@pytest.mark.slow
def test_ray_executor_gives_the_local_results(tmp_path):
    if ray is None:
        pytest.skip("the [cluster] extra (ray) is not installed")
    from activemocap.cli import main

    try:
        assert main(FLIGHT + ["--out", str(tmp_path / "local")]) == 0
        assert main(FLIGHT + ["--executor", "ray", "--jobs", "2", "--out", str(tmp_path / "ray")]) == 0
        assert not ray.is_initialized()  # the Ray the command started, it shut down
    finally:
        if ray.is_initialized():
            ray.shutdown()
    local, remote = _episodes(tmp_path / "local"), _episodes(tmp_path / "ray")
    assert [(e["policy"], e["seed"]) for e in local] == [("active", 0), ("random", 0)]
    assert remote == local  # bit for bit: every error, trajectory point and counter


def test_ray_address_needs_the_ray_executor(tmp_path, capsys):
    from activemocap.cli import main

    assert main(FLIGHT + ["--ray-address", "127.0.0.1:1", "--out", str(tmp_path / "x")]) == 2
    assert "--ray-address: only with --executor ray" in capsys.readouterr().err


def test_a_shipped_clip_is_written_where_the_worker_lacks_it(tmp_path, monkeypatch):
    from activemocap.experiments.ray_executor import _localised, clip_bundle

    here = tmp_path / "driver"
    here.mkdir()
    (here / "07_05.amc").write_bytes(b"the motion")
    (here / "07.asf").write_bytes(b"the skeleton")
    spec = str(here / "07_05.amc")
    bundle = clip_bundle(spec)
    assert sorted(bundle) == [str(here / "07.asf"), spec]  # the skeleton beside it goes too
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path / "worker_tmp"))
    assert _localised((spec, "active", 0), {spec: bundle}) == (spec, "active", 0)  # the same bytes here: as it is

    moved = {str(tmp_path / "elsewhere" / name): data for name, data in
             (("07_05.amc", b"the motion"), ("07.asf", b"the skeleton"))}  # the driver's paths, absent on this worker
    gone = str(tmp_path / "elsewhere" / "07_05.amc")
    copy, policy, seed = _localised((gone, "active", 0), {gone: moved})
    assert (policy, seed) == ("active", 0) and copy != gone and copy.endswith("/07_05.amc")
    assert Path(copy).read_bytes() == b"the motion" and (Path(copy).parent / "07.asf").read_bytes() == b"the skeleton"

    paired = f"{here / '07_05.amc'}:{here / '07.asf'}"
    other = {str(here / "07_05.amc"): b"another motion", str(here / "07.asf"): b"the skeleton"}  # other bytes here
    amc, asf = _localised((paired,), {paired: other})[0].split(":")
    assert Path(amc).read_bytes() == b"another motion" and Path(asf).read_bytes() == b"the skeleton"
    assert Path(amc).parent == Path(asf).parent != here


@pytest.mark.optional
@pytest.mark.slow
def test_ctrl_c_stops_a_ray_eval_and_its_local_ray(tmp_path):
    """Ctrl-C to the whole group once an episode is in: exit 130, one line, the episode kept, no process of the
    command's session left (the raylet, the GCS, the workers)."""
    if ray is None:
        pytest.skip("the [cluster] extra (ray) is not installed")
    import signal

    from tests.test_eval_stop_resume import _start, _stop

    out = tmp_path / "stopped"
    proc = _start(["eval", "flight", "--motion", "walk", "--policies", "active", "--seeds", "4", "--frames", "6",
                   "--executor", "ray", "--jobs", "1"], out)
    status, stdout, stderr, _ = _stop(proc, out, signal.SIGINT, group=True)
    assert status == 130, stderr[-2000:]
    assert "Traceback" not in stderr
    assert "stopped by the user after" in stdout and "of 4 episodes" in stdout
    doc = json.loads((out / "results.json").read_text())
    assert doc["complete"] is False and 1 <= len(doc["episodes"]) < 4
