"""``zenoh.config_file``: a Zenoh JSON5 config passed through whole, and the access-control example of
docs/messages.md run as written (only the port and the passwords file's path replaced)."""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest

import config
from activemocap.cli import main
from core.zenoh_io import BlockingSubscription, Publisher, ZenohError, close_quietly, open_session, open_session_from_config

DOCS = Path(__file__).resolve().parents[1] / "docs" / "messages.md"


def _docs_configs() -> tuple[str, str]:
    blocks = re.findall(r"```json5\n(.*?)```", DOCS.read_text(), flags=re.S)
    router = next(b for b in blocks if "zenoh-router.json5" in b)
    client = next(b for b in blocks if "zenoh-daemon.json5" in b)
    return router, client


@pytest.mark.network
def test_the_documented_access_control_lets_only_the_bridge_publish_observations_and_the_daemon_plans(tmp_path, tcp_port):
    router_text, client_text = _docs_configs()
    users = tmp_path / "users.txt"
    users.write_text("bridge:b-secret\ndaemon:d-secret\nviewer:v-secret\n")
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    router_file = tmp_path / "router.json5"
    router_file.write_text(router_text.replace("tcp/127.0.0.1:7447", endpoint)
                           .replace("/etc/activemocap/zenoh-users.txt", str(users)))

    def client(user: str, password: str) -> str:
        path = tmp_path / f"{user}.json5"
        path.write_text(client_text.replace("tcp/127.0.0.1:7447", endpoint)
                        .replace('user: "daemon", password: "change-me"', f'user: "{user}", password: "{password}"'))
        return str(path)

    router = open_session(config_file=str(router_file))
    sessions = {name: open_session(config_file=client(user, pw)) for name, user, pw in (
        ("bridge", "bridge", "b-secret"), ("daemon", "daemon", "d-secret"),
        ("intruder", "viewer", "v-secret"), ("listener", "viewer", "v-secret"))}
    publishers = {(who, kind): Publisher(sessions[who], f"activemocap/drone1/{kind}")
                  for who in ("bridge", "daemon", "intruder") for kind in ("observation", "plan", "health")}
    got: list[str] = []  # every sample (a newest-only mailbox would keep the last one only)
    sub = sessions["listener"].declare_subscriber("activemocap/drone1/**", lambda s: got.append(s.payload.to_bytes().decode()))
    try:
        deadline = time.monotonic() + 10.0
        while not all(p.has_subscribers for p in publishers.values()) and time.monotonic() < deadline:
            time.sleep(0.02)
        for (who, kind), pub in publishers.items():
            pub.put(f"{who}:{kind}".encode())
            time.sleep(0.02)
        time.sleep(1.0)
    finally:
        sub.undeclare()
        close_quietly(*publishers.values(), *sessions.values(), router)
    assert sorted(set(got)) == ["bridge:health", "bridge:observation", "daemon:health", "daemon:plan", "intruder:health"]


@pytest.mark.network
def test_the_config_file_is_used_whole_over_the_endpoint_keys(tmp_path, tcp_port):
    """The file says where to listen; the [zenoh] keys (which would connect to 7447) are not applied."""
    path = tmp_path / "peer.json5"
    path.write_text(f'{{ mode: "peer", listen: {{ endpoints: ["tcp/127.0.0.1:{tcp_port}"] }},'
                    ' scouting: { multicast: { enabled: false } } }\n')
    cfg = config.load(overrides={"zenoh.config_file": str(path), "zenoh.connect": ["tcp/127.0.0.1:1"]})
    listening = open_session_from_config(cfg)
    other = open_session(connect=[f"tcp/127.0.0.1:{tcp_port}"])
    try:
        with BlockingSubscription(listening, "test/file") as sub, Publisher(other, "test/file") as pub:
            deadline = time.monotonic() + 10.0
            while not pub.has_subscribers and time.monotonic() < deadline:
                time.sleep(0.02)
            pub.put(b"over the file's endpoint")
            assert sub.get(timeout_s=5.0).payload == b"over the file's endpoint"
    finally:
        close_quietly(other, listening)


def test_a_bad_config_file_is_one_line_naming_it(tmp_path, capsys, monkeypatch):
    import logging

    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', listen: { endpoints: [ \n")
    with pytest.raises(ZenohError, match=r"zenoh.config_file .*bad.json5: not a valid Zenoh config"):
        open_session(config_file=str(bad))
    monkeypatch.setattr("service.daemon.runner.run_daemon", lambda *a, **k: pytest.fail("the daemon started"))
    root_handlers = list(logging.getLogger().handlers)
    try:
        for target, words in ((bad, "not a valid Zenoh config"), (tmp_path / "missing.json5", "not found")):
            daemon_config = tmp_path / "daemon.toml"
            daemon_config.write_text(f'[zenoh]\nconfig_file = "{target}"\n')
            assert main(["run", "--config", str(daemon_config)]) == 2
            lines = [x for x in capsys.readouterr().err.splitlines() if x.strip()]
            assert len(lines) == 1 and str(target) in lines[0] and words in lines[0], lines
            sim_config = tmp_path / "sim.toml"
            sim_config.write_text(f'[sim]\nzenoh_config_file = "{target}"\n')
            assert main(["sim", "--config", str(sim_config)]) == 2
            lines = [x for x in capsys.readouterr().err.splitlines() if x.strip()]
            assert len(lines) == 1 and "sim.zenoh_config_file" in lines[0] and str(target) in lines[0], lines
    finally:
        for handler in list(logging.getLogger().handlers):
            if handler not in root_handlers:
                logging.getLogger().removeHandler(handler)
