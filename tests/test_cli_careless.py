"""Careless input, as a new user types it: each case is one line that names the option, key or file,
exit status 2, no traceback, checked before any work starts (the work function is replaced by one
that fails the test if called) and nothing written."""

from __future__ import annotations

import logging

import pytest

from activemocap.cli import main
from config import DEFAULT_PATH



@pytest.fixture(autouse=True)
def _root_logging_restored():
    """``main`` installs a stderr handler on the root logger (pytest's captured stream): take it away again."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for handler in list(root.handlers):
        if handler not in handlers:
            root.removeHandler(handler)
    root.setLevel(level)


def _forbid(monkeypatch, target: str) -> None:
    module, _, name = target.rpartition(".")

    def started(*args, **kwargs):
        raise AssertionError(f"{target} ran: the argument should have been refused before any work")

    monkeypatch.setattr(f"{module}.{name}", started)


def _non_utf8(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes("[sim]\nmotion = \"caf\xe9\"\n".encode("latin-1"))
    return path


def _a_file(tmp_path):
    path = tmp_path / "results"
    path.write_text("not a folder\n")
    return path


def _a_recording(tmp_path):
    from service.recording.mcap_file import McapRecorder

    return McapRecorder(tmp_path / "flight.mcap", "activemocap/drone1").close()


def _a_log(tmp_path):
    from tests.support.flightmodel import write_synthetic_log

    return write_synthetic_log(tmp_path / "flight.csv", n_steps=120)


def _config_naming_params(tmp_path, params):
    path = tmp_path / "my.toml"
    path.write_text(f'[daemon]\nflightmodel_params = "{params}"\n')
    return path


def _config(tmp_path, text):
    path = tmp_path / "my.toml"
    path.write_text(text)
    return path


def _unfitted_params(tmp_path):
    path = tmp_path / "params.toml"
    path.write_text('[flightmodel]\nkind = "gain"\ninput_xy = 1.0\n')
    return path


CASES = [
    # (name, argv(tmp_path), work that must not start, words the line must contain)
    ("demo-motion-typo", lambda d: ["demo", "--motion", "wlak"], "activemocap.demo.run_demo", ["--motion wlak"]),
    ("demo-negative-seed", lambda d: ["demo", "--seed", "-1"], "activemocap.demo.run_demo", ["--seed -1", ">= 0"]),
    ("demo-json-missing-dir", lambda d: ["demo", "--json", str(d / "nonexistent" / "x.json")],
     "activemocap.demo.run_demo", ["--json", "does not exist"]),
    ("demo-json-is-a-folder", lambda d: ["demo", "--json", str(d)], "activemocap.demo.run_demo", ["--json", "is a folder"]),
    ("demo-out-is-a-file", lambda d: ["demo", "--out", str(_a_file(d))], "activemocap.demo.run_demo",
     ["--out", "is not a folder"]),
    ("demo-record-missing-dir", lambda d: ["demo", "--record", str(d / "nonexistent" / "x.mcap")],
     "activemocap.demo.run_demo", ["--record", "does not exist"]),
    ("fuse-json-missing-dir", lambda d: ["fuse", "--json", str(d / "nonexistent" / "x.json")],
     "activemocap.fuse_cli.run_fuse", ["--json", "does not exist"]),
    ("fuse-negative-seed", lambda d: ["fuse", "--seed", "-1"], "activemocap.fuse_cli.run_fuse", ["--seed -1"]),
    ("fuse-non-utf8-config", lambda d: ["fuse", "--config", str(_non_utf8(d))], "activemocap.fuse_cli.run_fuse",
     ["latin1.toml", "not UTF-8"]),
    ("fuse-config-is-a-folder", lambda d: ["fuse", "--config", str(d)], "activemocap.fuse_cli.run_fuse", ["is a folder"]),
    ("run-config-is-a-folder", lambda d: ["run", "--config", str(d)], "service.daemon.runner.run_daemon", ["is a folder"]),
    ("run-malformed-url", lambda d: ["run", "--vehicle", "udpin:/0.0.0.0:47911"], "service.daemon.runner.run_daemon",
     ["--vehicle udpin:/0.0.0.0:47911", "SCHEME://ADDRESS"]),
    ("run-url-without-port", lambda d: ["run", "--vehicle", "udpin://0.0.0.0"], "service.daemon.runner.run_daemon",
     ["--vehicle", "HOST:PORT"]),
    ("sim-negative-seed", lambda d: ["sim", "--seed", "-1"], "core.zenoh_io.open_session", ["--seed -1"]),
    ("sim-still-s-with-until-capture", lambda d: ["sim", "--still", "until-capture", "--still-s", "5"],
     "core.zenoh_io.open_session", ["--still-s", "--still fixed"]),
    ("eval-teleport-out-is-a-file", lambda d: ["eval", "teleport", "--frames", "8", "--seeds", "1", "--out", str(_a_file(d))],
     "activemocap.experiments.teleport.run_episode", ["--out", "is not a folder"]),
    ("eval-flight-out-is-a-file", lambda d: ["eval", "flight", "--motion", "walk", "--out", str(_a_file(d))],
     "activemocap.experiments.flight.run_experiment", ["--out", "is not a folder"]),
    ("flightmodel-fit-a-folder", lambda d: ["flightmodel", "fit", str(d), "--out", str(d / "p.toml")],
     "flightmodel.fit.fit_logs", ["is a folder, not a flight log"]),
    ("flightmodel-eval-a-whole-config", lambda d: ["flightmodel", "eval", "--params", str(DEFAULT_PATH), str(_a_log(d))],
     "flightmodel.fit.evaluate_logs", [f"{DEFAULT_PATH}: not a flight-model parameter file", "unexpected [camera]"]),
    ("flightmodel-eval-params-not-fitted", lambda d: ["flightmodel", "eval", "--params", str(_unfitted_params(d)), str(_a_log(d))],
     "flightmodel.fit.evaluate_logs", ["params.toml: not a fitted", "lacks alpha_xy, alpha_z, input_z"]),
    ("run-flightmodel-params-a-whole-config", lambda d: ["run", "--config", str(_config_naming_params(d, DEFAULT_PATH))],
     "service.daemon.runner.run_daemon", ["'daemon.flightmodel_params'", f"{DEFAULT_PATH}: not a flight-model parameter file"]),
    ("config-key-typo", lambda d: ["run", "--config", str(_config(d, "[mission]\ncapture_frame = 5\n"))],
     "service.daemon.runner.run_daemon", ["unknown config key 'mission.capture_frame'; did you mean 'mission.capture_frames'?"]),
    ("config-key-in-the-wrong-table", lambda d: ["run", "--config", str(_config(d, "[candidates]\nstart_radius = 5.0\n"))],
     "service.daemon.runner.run_daemon", ["unknown config key 'candidates.start_radius'; did you mean 'mission.start_radius_m'?"]),
    ("config-table-typo", lambda d: ["fuse", "--config", str(_config(d, "[misson]\ncapture_frames = 5\n"))],
     "activemocap.fuse_cli.run_fuse", ["unknown config key 'misson'; did you mean 'mission'?"]),
    ("config-value-out-of-bounds", lambda d: ["run", "--config", str(_config(d, "[mission]\nstart_radius_m = 200.0\n"))],
     "service.daemon.runner.run_daemon", ["'mission.start_radius_m' = 200.0", "must be within [0.5, 100.0]"]),
    ("config-value-outside-the-safety-band", lambda d: ["run", "--config", str(_config(d, "[mission]\nstart_radius_m = 1.0\n"))],
     "service.daemon.runner.run_daemon", ["'mission.start_radius_m' = 1.0", "safety.min_subject_distance_m = 3.0",
                                          "safety.max_subject_distance_m = 12.0"]),
    ("sim-write-configs-under-a-file", lambda d: ["sim", "--drones", "2", "--write-configs", str(_a_file(d) / "configs")],
     "core.zenoh_io.open_session", ["--write-configs", "is not a folder"]),
    ("view-save-under-a-file", lambda d: ["view", str(_a_recording(d)), "--save", str(_a_file(d) / "flight.rrd")],
     "activemocap.view_cli._replay", ["--save", "is not a folder"]),
    ("view-save-missing-dir", lambda d: ["view", str(_a_recording(d)), "--save", str(d / "nonexistent" / "flight.rrd")],
     "activemocap.view_cli._replay", ["--save", "does not exist"]),
]


@pytest.mark.parametrize("name,argv,work,words", CASES, ids=[c[0] for c in CASES])
def test_careless_input_is_one_line_exit_2_before_any_work(name, argv, work, words, tmp_path, monkeypatch, capsys):
    args = argv(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    _forbid(monkeypatch, work)
    assert main(args) == 2
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in captured.err and "Traceback" not in captured.out, captured.err
    assert lines[0].startswith(f"activemocap {args[0]}: error: ")
    for word in words:
        assert word in lines[0], lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing half-written


READ_ONLY_CASES = [
    # (name, argv(tmp_path, read-only folder), work that must not start, option)
    ("view-save", lambda d, ro: ["view", str(_a_recording(d)), "--save", str(ro / "flight.rrd")],
     "activemocap.view_cli._replay", "--save"),
    ("sim-write-configs", lambda d, ro: ["sim", "--drones", "2", "--write-configs", str(ro)],
     "core.zenoh_io.open_session", "--write-configs"),
]


@pytest.mark.parametrize("name,argv,work,option", READ_ONLY_CASES, ids=[c[0] for c in READ_ONLY_CASES])
def test_a_read_only_folder_is_refused_before_any_work(name, argv, work, option, tmp_path, monkeypatch, capsys):
    import os

    folder = tmp_path / "read_only"
    folder.mkdir()
    args = argv(tmp_path, folder)
    folder.chmod(0o555)
    try:
        if os.access(folder, os.W_OK):
            pytest.skip("a 0o555 folder is still writable here (running as root); the file-as-folder cases cover it")
        _forbid(monkeypatch, work)
        assert main(args) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"activemocap {args[0]}: error: {option}") and "not writable" in err, err
        assert len(err.splitlines()) == 1 and not list(folder.iterdir())
    finally:
        folder.chmod(0o755)


def test_a_config_with_a_negative_seed_names_the_key(tmp_path, capsys):
    path = tmp_path / "seed.toml"
    path.write_text("[sim]\nseed = -1\n")
    assert main(["fuse", "--config", str(path), "--frames", "2"]) == 2
    err = capsys.readouterr().err
    assert "'sim.seed' = -1 is outside" in err and str(path) in err


def test_a_flight_log_cut_off_mid_row_keeps_its_complete_rows(tmp_path, caplog):
    """A crash or a dead battery cuts the last row, with or without a line end: the complete rows are
    kept and the reader says how many it dropped; a bad row in the middle is still an error."""
    from flightmodel.logs import FlightLogError, read_log
    from tests.test_flightmodel_logs import _good_lines, _write

    lines = _good_lines()
    whole = read_log(_write(tmp_path / "whole.csv", lines))
    for name, text in (("cut_newline.csv", "\n".join(lines) + "\n" + lines[-1][:12] + "\n"),
                       ("cut_no_newline.csv", "\n".join(lines) + "\n" + lines[-1][:12]),
                       ("cut_number.csv", "\n".join(lines[:-1]) + "\n" + lines[-1].rsplit(",", 1)[0] + ",0.\n")):
        path = tmp_path / name
        path.write_text(text)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="activemocap.flightmodel"):
            steps = read_log(path)
        assert len(steps) >= len(whole) - 1
        messages = [r.getMessage() for r in caplog.records]
        if name != "cut_number.csv":
            assert len(messages) == 1 and str(path) in messages[0] and "kept the 200 complete rows, dropped 1" in messages[0]
    middle = lines[:50] + [lines[50][:12]] + lines[51:]
    with pytest.raises(FlightLogError, match="line 51 has"):
        read_log(_write(tmp_path / "middle.csv", middle))


def test_flightmodel_fit_cli_accepts_a_cut_off_log_and_says_so(tmp_path, caplog):
    from tests.support.flightmodel import write_synthetic_log

    path = write_synthetic_log(tmp_path / "flight.csv", n_steps=120)
    text = path.read_text()
    path.write_text(text + text.splitlines()[-1][:20])  # the battery died while this row was written
    out = tmp_path / "params.toml"
    with caplog.at_level(logging.WARNING, logger="activemocap.flightmodel"):
        assert main(["flightmodel", "fit", str(path), "--out", str(out)]) == 0
    assert out.is_file()
    assert any("dropped 1" in r.getMessage() for r in caplog.records)


@pytest.mark.slow
def test_the_loopback_child_failing_at_start_is_reported_at_once():
    """Before: 'did not start within 60 s', 3.6 s after the child's traceback."""
    from activemocap.loopback import SimProcess, SimSpec

    with pytest.raises(RuntimeError, match="exited with status 1 before it was ready"):
        SimProcess(SimSpec(mavlink_port=1, zenoh_port=1, motion="wlak")).start()


def _motion_refused(spec: str, monkeypatch, capsys) -> str:
    """``fuse --motion SPEC`` refused in one line before the capture is simulated."""
    _forbid(monkeypatch, "service.fusion.calibration.calibrate")
    assert main(["fuse", "--motion", spec, "--frames", "2"]) == 2
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    assert lines[0].startswith("activemocap fuse: error: ")
    return lines[0]


def test_an_amc_on_a_skeleton_with_other_dofs_names_both_files_and_the_bone(tmp_path, monkeypatch, capsys):
    """A skeleton whose right femur turns about one axis, a motion that gives it three angles."""
    import re

    from tests.support.motion import asf_text, write_asf_amc

    amc = write_asf_amc(tmp_path, [{}, {}])
    other = tmp_path / "other_skeleton.asf"
    other.write_text(re.sub(r"(name rfemur\n(?:.*\n)*?)    dof rx ry rz", r"\1    dof rx", asf_text(), count=1))
    line = _motion_refused(f"{amc}:{other}", monkeypatch, capsys)
    assert str(amc) in line and str(other) in line and "bone rfemur needs 1 value (dof rx" in line and "got 3" in line


def test_a_cmu_trial_on_another_subjects_skeleton_is_refused(tmp_path, monkeypatch, capsys):
    """CMU skeletons share their bones and dofs, so 42_01.amc reads on 43.asf: the subject numbers tell them apart."""
    from tests.support.motion import asf_text, write_asf_amc

    amc = write_asf_amc(tmp_path, [{}, {}], subject="42")
    other = tmp_path / "43.asf"
    other.write_text(asf_text(rtibia_axis="0 90 0"))
    line = _motion_refused(f"{amc}:{other}", monkeypatch, capsys)
    assert str(amc) in line and str(other) in line and "subject 42" in line and "subject 43's" in line and "42.asf" in line


@pytest.mark.shared_data
def test_the_walk_on_the_runners_skeleton_is_refused(cmu_dir, monkeypatch, capsys):
    """07_05.amc (subject 7's walk) with 09.asf (subject 9): before, it animated subject 9's body silently."""
    from sim_bridge.motion import MotionError, read_articulated

    amc, asf = cmu_dir / "07_05.amc", cmu_dir / "09.asf"
    with pytest.raises(MotionError, match="subject 07, but the skeleton .*09.asf is subject 09's"):
        read_articulated(f"{amc}:{asf}")
    line = _motion_refused(f"{amc}:{asf}", monkeypatch, capsys)
    assert str(amc) in line and str(asf) in line
    assert read_articulated(f"{amc}:{cmu_dir / '07.asf'}").name == "07_05.amc"  # its own skeleton, given explicitly


def test_flightmodel_eval_logs_which_parameters_it_loaded_and_from_where(tmp_path, caplog, capsys):
    from flightmodel.params import FlightModelParams, save_params

    params = tmp_path / "fitted.toml"
    save_params(params, FlightModelParams(alpha_xy=0.3), {"logs": ["a.csv", "b.csv"]})
    with caplog.at_level(logging.INFO, logger="activemocap.flightmodel"):
        assert main(["flightmodel", "eval", "--params", str(params), str(_a_log(tmp_path))]) == 0
    loaded = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO and "flight-model parameters from" in r.getMessage()]
    assert len(loaded) == 1 and str(params.resolve()) in loaded[0], loaded
    assert "fitted on 2 log(s)" in loaded[0] and "kind gain" in loaded[0] and "alpha_xy 0.3" in loaded[0]


def test_a_config_files_flightmodel_params_is_relative_to_the_config_files_folder(tmp_path, monkeypatch, capsys):
    """``daemon.flightmodel_params = "params.toml"`` in site/my.toml names site/params.toml, wherever the command
    runs (here: the repository root); a dotted override (the command line's) stays relative to the working directory."""
    import config
    from flightmodel.params import FlightModelParams, save_params
    from service.daemon.runner import flight_params
    from service.daemon.settings import DaemonSettings

    site = tmp_path / "site"
    site.mkdir()
    cfg_path = site / "my.toml"
    cfg_path.write_text('[daemon]\nflightmodel_params = "params.toml"\n')
    _forbid(monkeypatch, "service.daemon.runner.run_daemon")
    assert main(["run", "--config", str(cfg_path)]) == 2  # not there yet: the error names where it looked
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{site / 'params.toml'} not found" in err, err

    save_params(site / "params.toml", FlightModelParams(alpha_xy=0.3))
    settings = DaemonSettings.from_config(config.load(cfg_path))
    assert settings.loop.flightmodel_params == str(site / "params.toml")
    assert flight_params(settings).alpha_xy == 0.3
    assert config.load(overrides={"daemon.flightmodel_params": "params.toml"}).get_key("daemon.flightmodel_params") == "params.toml"
    absolute = tmp_path / "abs.toml"
    absolute.write_text(f'[daemon]\nflightmodel_params = "{site / "params.toml"}"\n')
    assert config.load(absolute).get_key("daemon.flightmodel_params") == str(site / "params.toml")


def test_config_errors_suggest_only_near_keys_and_name_one_sided_bounds(tmp_path, monkeypatch):
    import config
    import config.bounds

    path = tmp_path / "my.toml"
    path.write_text("[mission]\nxyzzy = 1\n")
    with pytest.raises(config.ConfigError) as unknown:
        config.load(path)
    assert str(unknown.value).endswith("unknown config key 'mission.xyzzy'")  # nothing near: no guess
    path.write_text("[fusion.reconstruction_weights]\nprojecton = 1.0\n")
    with pytest.raises(config.ConfigError, match=r"did you mean 'fusion\.reconstruction_weights\.projection' or "
                                                 r"'fusion\.decision_weights\.projection'\?$"):
        config.load(path)  # a tie: the key of its own table first
    monkeypatch.setitem(config.bounds.BOUNDS, "mission.start_radius_m", (0.5, None))
    path.write_text("[mission]\nstart_radius_m = 0.1\n")
    with pytest.raises(config.ConfigError, match=r"'mission\.start_radius_m' = 0\.1 is outside its bounds: must be >= 0\.5$"):
        config.load(path)
