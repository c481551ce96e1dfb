"""deploy/'s files are what they claim: configs Zenoh accepts, a deployment file launch
understands, systemd units that stop by SIGTERM, certificates openssl verifies, and the docs'
consumer example is the file the tests run."""

from __future__ import annotations

import json
import re
import shutil
import stat
import subprocess
from pathlib import Path

import numpy as np
import pytest
import zenoh

from microforce.bus.cli import COMMANDS
from microforce.bus.errors import ConfigError
from microforce.bus.frame import Frame, encode_frame
from microforce.bus.session import RECONNECT_RETRY, ZenohOptions, zenoh_config
from microforce.deploy import launch, status, zenoh_cli_codec

pytestmark = pytest.mark.unit
ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
ROUTER_CONFIGS = sorted(DEPLOY.glob("router-*.json5"))
CLIENT_CONFIGS = sorted(DEPLOY.glob("client-*.json5"))
PEER_CONFIGS = sorted(DEPLOY.glob("peer-*.json5"))


def test_there_is_a_router_config_for_each_security_variant() -> None:
    names = {p.name for p in ROUTER_CONFIGS}
    assert names >= {
        "router-lab.json5",
        "router-tls.json5",
        "router-mtls.json5",
        "router-userpass.json5",
        "router-acl.json5",
        "router-acl-mtls.json5",
    }
    assert {p.name for p in CLIENT_CONFIGS} >= {
        "client-lab.json5",
        "client-tls.json5",
        "client-mtls.json5",
        "client-userpass.json5",
    }


@pytest.mark.parametrize(
    "path", ROUTER_CONFIGS + CLIENT_CONFIGS + PEER_CONFIGS, ids=lambda p: p.name
)
def test_every_config_is_valid_zenoh_with_explicit_endpoints_and_fast_reconnection(
    path: Path,
) -> None:
    config = zenoh.Config.from_file(str(path))
    mode = json.loads(config.get_json("mode"))
    assert mode == path.name.split("-")[0]  # router-, client-, peer-
    assert json.loads(config.get_json("scouting/gossip/enabled")) is False
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("transport/shared_memory/enabled")) is False
    retry = json.loads(config.get_json("connect/retry"))
    assert retry["period_max_ms"] <= 1000
    endpoints = json.loads(config.get_json("listen/endpoints" if mode == "router" else
                                           "connect/endpoints"))  # fmt: skip
    assert endpoints, "explicit endpoints"
    if mode == "peer":  # a peer listens only where it is meant to be linked to
        listen = json.loads(config.get_json("listen/endpoints"))
        assert isinstance(listen, list)
        assert bool(listen) == ("estimator" in path.name)
    secure = any(word in path.name for word in ("tls", "mtls"))
    assert all(e.startswith("tls/") for e in endpoints) == secure


def test_the_acl_lets_only_the_acquisition_host_publish_adc_and_the_estimator_its_estimates() -> (
    None
):
    for name, attribute in (
        ("router-acl.json5", "usernames"),
        ("router-acl-mtls.json5", "cert_common_names"),
    ):
        acl = json.loads(zenoh.Config.from_file(str(DEPLOY / name)).get_json("access_control"))
        assert acl["enabled"] and acl["default_permission"] == "deny"
        rules = {r["id"]: r for r in acl["rules"]}
        subjects = {s["id"]: s for s in acl["subjects"]}
        policy = {p["rules"][0]: p["subjects"] for p in acl["policies"]}
        assert rules["publish-adc"]["key_exprs"] == ["microforce/*/adc", "microforce/*/truth"]
        assert subjects[policy["publish-adc"][0]][attribute] == ["acquisition"]
        assert subjects[policy["publish-estimates"][0]][attribute] == ["estimator"]


@pytest.mark.parametrize("name", ["peer-estimator-acl-mtls.json5", "peer-estimator-acl.json5"])
def test_the_direct_estimator_authenticates_every_link_and_lets_only_acquisition_put_adc(
    name: str,
) -> None:
    config = zenoh.Config.from_file(str(DEPLOY / name))
    acl = json.loads(config.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    policy = {p["rules"][0]: p["subjects"] for p in acl["policies"]}
    assert rules["publish-adc"]["key_exprs"] == ["microforce/*/adc", "microforce/*/truth"]
    assert rules["publish-adc"]["flows"] == ["ingress"]
    attribute = "cert_common_names" if "mtls" in name else "usernames"
    assert subjects[policy["publish-adc"][0]][attribute] == ["acquisition"]
    listen = json.loads(config.get_json("listen/endpoints"))
    if "mtls" in name:
        assert all(e.startswith("tls/") for e in listen)
        assert json.loads(config.get_json("transport/link/tls/enable_mtls")) is True
    else:
        assert json.loads(config.get_json("transport/auth/usrpwd/dictionary_file"))
    assert launch._unguarded(listen, config) is None


DIRECT = ("deployment-direct.toml", "deployment-direct-mtls.toml")


@pytest.mark.parametrize("name", DIRECT)
def test_the_direct_deployments_link_acquire_and_the_estimator_and_keep_the_router(
    name: str,
) -> None:
    path = DEPLOY / name
    data = launch.load_deployment(path)
    hosts = {h: data["hosts"][h]["address"] for h in data["hosts"]}
    proto = "tls" if "mtls" in name else "tcp"
    router, estimator = f"{proto}/{hosts['router']}:7447", f"{proto}/{hosts['compute']}:7448"
    argv = {}
    for host in data["hosts"]:
        for spec in launch.host_processes(path, data, host):
            argv[spec.name] = list(spec.argv)

    def values(command: str, flag: str) -> list[str]:
        words = argv[command]
        return [words[i + 1] for i, word in enumerate(words) if word == flag]

    assert values("acquire", "--connect") == [router, estimator]
    assert values("estimate", "--listen") == [estimator]
    assert values("estimate", "--connect") == [router]
    for consumer in ("record", "visualize"):
        assert values(consumer, "--connect") == [router] and not values(consumer, "--listen")
    launch.check_direct_links(path, data, "compute")


def _secured_copy(tmp_path: Path, old: str, new: str, config: str | None = None) -> Path:
    """deployment-direct-mtls.toml with one line changed, its configs referred to by path
    (`config`, if given, is the estimator's config text to use instead)."""
    text = (DEPLOY / "deployment-direct-mtls.toml").read_text()
    for shipped in ("router-acl-mtls.json5", "peer-acquisition-mtls.json5",
                    "peer-estimator-acl-mtls.json5"):  # fmt: skip
        text = text.replace(f'"{shipped}"', json.dumps(str(DEPLOY / shipped)))
    if config is not None:
        (tmp_path / "estimator.json5").write_text(config)
    assert old in text
    path = tmp_path / "d.toml"
    path.write_text(text.replace(old, new))
    return path


@pytest.mark.parametrize(
    ("change", "why"),
    [
        ("no config", "it has no zenoh_config of its own"),
        ("no acl", "its zenoh_config has no access_control"),
        ("gossip", "its zenoh_config turns gossip on"),
        ("plain tcp", "authenticates no link"),
    ],
)
def test_launch_refuses_a_listening_peer_that_would_bypass_the_routers_acl(
    tmp_path: Path, change: str, why: str
) -> None:
    shipped = (DEPLOY / "peer-estimator-acl-mtls.json5").read_text()
    line = f"zenoh_config = {json.dumps(str(DEPLOY / 'peer-estimator-acl-mtls.json5'))}"
    own = f"zenoh_config = {json.dumps(str(tmp_path / 'estimator.json5'))}"
    if change == "no config":
        path = _secured_copy(tmp_path, line, 'mode = "peer"')
    elif change == "no acl":
        config = shipped.replace("access_control: {\n    enabled: true", "access_control: {\n"
                                 "    enabled: false")  # fmt: skip
        assert config != shipped
        path = _secured_copy(tmp_path, line, own, config)
    elif change == "gossip":
        config = shipped.replace("gossip: { enabled: false }", "gossip: { enabled: true }")
        path = _secured_copy(tmp_path, line, own, config)
    else:
        path = _secured_copy(tmp_path, 'listen = ["tls/{compute}:7448"]',
                             'listen = ["tcp/{compute}:7448"]')  # fmt: skip
    data = launch.load_deployment(path)
    with pytest.raises(ConfigError, match="do not cross the router") as error:
        launch.check_direct_links(path, data, "compute")
    assert why in str(error.value)
    # Without access control on the router there is nothing to bypass: the lab's plain
    # direct deployment is accepted as it is.
    plain = DEPLOY / "deployment-direct.toml"
    launch.check_direct_links(plain, launch.load_deployment(plain), "compute")


def test_session_defaults_reconnect_within_a_second_unless_the_file_says_otherwise(
    tmp_path: Path,
) -> None:
    config = zenoh_config(ZenohOptions())
    assert json.loads(config.get_json("connect/retry"))["period_max_ms"] == 1000
    silent = tmp_path / "silent.json5"
    silent.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:1"] } }')
    from_file = zenoh_config(ZenohOptions(config_file=silent))
    assert (
        json.loads(from_file.get_json("connect/retry"))["period_init_ms"]
        == (RECONNECT_RETRY["period_init_ms"])
    )
    assert json.loads(from_file.get_json("connect/timeout_ms")) == {"client": 10000}
    own = tmp_path / "own.json5"
    own.write_text(
        '{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:1"], timeout_ms: 1500,'
        " retry: { period_init_ms: 3000, period_max_ms: 3000, period_increase_factor: 1 } } }"
    )
    kept = zenoh_config(ZenohOptions(config_file=own))
    assert json.loads(kept.get_json("connect/retry"))["period_init_ms"] == 3000
    assert json.loads(kept.get_json("connect/timeout_ms")) == 1500


def test_peers_link_only_where_told_gossip_off_and_no_listener_by_default(
    tmp_path: Path,
) -> None:
    silent = tmp_path / "silent.json5"
    silent.write_text('{ mode: "peer", connect: { endpoints: ["tcp/127.0.0.1:1"] } }')
    for options in (ZenohOptions(mode="peer"), ZenohOptions(mode="peer", config_file=silent)):
        config = zenoh_config(options)
        assert json.loads(config.get_json("scouting/gossip/enabled")) is False
        assert json.loads(config.get_json("listen/endpoints")) == []
    router = zenoh_config(ZenohOptions(mode="router", config_file=silent))
    assert json.loads(router.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    own = tmp_path / "own.json5"
    own.write_text('{ mode: "peer", scouting: { gossip: { enabled: true } } }')
    kept = zenoh_config(ZenohOptions(mode="peer", config_file=own))
    assert json.loads(kept.get_json("scouting/gossip/enabled")) is True  # the file's choice


def test_shared_memory_is_off_even_where_a_config_file_turns_it_on(tmp_path: Path) -> None:
    # With it on, a frozen consumer lost frames (tests/e2e/test_frozen_consumer.py).
    shm = tmp_path / "shm.json5"
    shm.write_text('{ mode: "client", transport: { shared_memory: { enabled: true } } }')
    for options in (ZenohOptions(), ZenohOptions(config_file=shm)):
        config = zenoh_config(options)
        assert json.loads(config.get_json("transport/shared_memory/enabled")) is False


def test_the_example_deployment_gives_every_host_its_processes_with_endpoints() -> None:
    path = DEPLOY / "deployment.toml"
    data = launch.load_deployment(path)
    router = data["hosts"]["router"]["address"]
    seen = set()
    for host in data["hosts"]:
        for spec in launch.host_processes(path, data, host):
            argv = list(spec.argv)
            command = argv[3] if argv[1:3] == ["-m", "microforce"] else argv[0]
            seen.add(command)
            assert "{" not in " ".join(argv)
            if command != "router":
                assert argv[argv.index("--connect") + 1] == f"tcp/{router}:7447"
    assert seen >= {"router", "acquire", "estimate", "record", "visualize"}


def test_launch_rejects_unknown_hosts_commands_and_keys(tmp_path: Path) -> None:
    path = tmp_path / "d.toml"
    path.write_text('[hosts.a]\n[[hosts.a.processes]]\ncommand = "up"\n')
    with pytest.raises(ConfigError, match="not a launchable command"):
        launch.host_processes(path, launch.load_deployment(path), "a")
    with pytest.raises(ConfigError, match="no host 'b'; hosts: a"):
        launch.host_processes(path, launch.load_deployment(path), "b")
    path.write_text('[hosts.a]\n[[hosts.a.processes]]\ncommand = "acquire"\nport = 1\n')
    with pytest.raises(ConfigError, match="unknown key"):
        launch.host_processes(path, launch.load_deployment(path), "a")
    path.write_text('[hosts.a]\n[[hosts.a.processes]]\ncommand = "acquire"\nconnect="{z}"\n')
    with pytest.raises(ConfigError, match=r"\{z\} names no host"):
        launch.host_processes(path, launch.load_deployment(path), "a")
    path.write_text("[hosts.a\n")
    with pytest.raises(ConfigError, match="not a readable TOML file"):
        launch.load_deployment(path)


def test_launch_maps_zenohd_to_its_own_flags(tmp_path: Path) -> None:
    path = tmp_path / "d.toml"
    path.write_text(
        '[hosts.r]\naddress = "192.0.2.1"\n[[hosts.r.processes]]\ncommand = "zenohd"\n'
        'zenoh_config = "router-lab.json5"\nlisten = ["tcp/{r}:7447"]\n'
    )
    (spec,) = launch.host_processes(path, launch.load_deployment(path), "r")
    assert spec.argv == ("zenohd", "-c", str(tmp_path / "router-lab.json5"), "-l",
                         "tcp/192.0.2.1:7447")  # fmt: skip


UNITS = sorted((DEPLOY / "systemd").glob("*.service"))


@pytest.mark.parametrize("unit", UNITS, ids=lambda p: p.name)
def test_systemd_units_stop_by_sigterm_and_restart_on_failure(unit: Path) -> None:
    text = unit.read_text()
    assert "KillSignal=SIGTERM" in text
    assert "Restart=on-failure" in text
    (exec_start,) = re.findall(r"^ExecStart=(.*)$", text, flags=re.M)
    words = exec_start.split()
    if words[0].endswith("/microforce"):
        assert words[1] in COMMANDS
    else:
        assert words[0].endswith("/zenohd")


def test_make_dev_certs_issues_a_ca_a_router_and_client_certificates(tmp_path: Path) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    script = DEPLOY / "make-dev-certs.sh"
    out = tmp_path / "certs"
    subprocess.run(
        ["bash", str(script), "-o", str(out), "--router-name", "lab-router",
         "--router-name", "192.0.2.7", "acquisition", "estimator"],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    for name in ("router", "acquisition", "estimator"):
        verify = subprocess.run(
            ["openssl", "verify", "-CAfile", str(out / "ca.pem"), str(out / f"{name}.pem")],
            capture_output=True, text=True, timeout=30,
        )  # fmt: skip
        assert verify.returncode == 0, verify.stderr
        assert stat.S_IMODE((out / f"{name}.key").stat().st_mode) == 0o600
    text = subprocess.run(
        ["openssl", "x509", "-in", str(out / "acquisition.pem"), "-noout", "-subject", "-ext",
         "subjectAltName"], capture_output=True, text=True, timeout=30, check=True,
    ).stdout  # fmt: skip
    assert "CN=acquisition" in text.replace(" = ", "=")
    san = subprocess.run(
        ["openssl", "x509", "-in", str(out / "router.pem"), "-noout", "-ext", "subjectAltName"],
        capture_output=True, text=True, timeout=30, check=True,
    ).stdout  # fmt: skip
    assert "DNS:lab-router" in san and "IP Address:192.0.2.7" in san
    bad = subprocess.run(["bash", str(script), "--bogus"], capture_output=True, timeout=30)
    assert bad.returncode == 2


def test_the_docs_consumer_example_is_the_file_the_tests_run() -> None:
    doc = (ROOT / "docs" / "consumer-example.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", doc, flags=re.S)
    assert (ROOT / "docs" / "examples" / "force_consumer.py").read_text() in blocks
    source = (ROOT / "docs" / "examples" / "force_consumer.py").read_text()
    imports = set(re.findall(r"^(?:import|from) (\w+)", source, flags=re.M))
    assert imports <= {"argparse", "json", "struct", "time", "zenoh"}


def test_the_zenoh_cli_decoder_prints_frames_with_units_and_json_on_one_line() -> None:
    frame = Frame(
        sensor="s1",
        seq=7,
        t0_ns=1_700_000_000_000_000_000,
        period_ns=40_000,
        channels={"force_n": np.array([1e-3, 2e-3]), "sigma_n": np.array([1e-5, 1e-5])},
    )
    line = zenoh_cli_codec.decode("microforce/s1/force", encode_frame(frame))
    assert line.startswith("microforce/s1/force seq=7 t0=2023-11-14T22:13:20.000000Z n=2 @25000")
    assert "force_n: mean=+1.5 mN min=+1 mN max=+2 mN" in line
    assert "sigma_n: mean=+10 µN" in line
    status_line = zenoh_cli_codec.decode("microforce/s1/status/x", b'{"a": 1,\n "b": [2]}')
    assert status_line == 'microforce/s1/status/x {"a":1,"b":[2]}'
    with pytest.raises(ValueError):
        zenoh_cli_codec.decode("microforce/s1/adc", b"not a frame")


def test_status_merges_tokens_and_messages_and_sums_the_losses_of_inputs() -> None:
    gatherer = status.Gatherer()
    gatherer.token("microforce/_proc/record/store-1/42", alive=True)
    gatherer.token("microforce/_proc/acquire/daq/7", alive=True)
    gatherer.token("microforce/_proc/acquire/daq/7", alive=False)
    message = {
        "schema": "microforce.status.v1",
        "process": "record",
        "sensor": "s1",
        "host": "store-1",
        "pid": 42,
        "time_ns": 1,
        "state": "running",
        "streams": {
            "adc": {
                "direction": "in",
                "frames": 10,
                "rate_hz": 25000.0,
                "gaps": 1,
                "lost_frames": 3,
                "rejected": 2,
                "out_of_order": 0,
            },
        },
    }
    gatherer.status("microforce/s1/status/record", json.dumps(message).encode())
    gatherer.status("microforce/s1/status/record", b"garbage")
    report = gatherer.report()
    assert report["totals"] == {
        "processes": 2, "alive": 1, "gaps": 1, "lost_frames": 3, "rejected": 2,
        "out_of_order": 0,
    }  # fmt: skip
    assert gatherer.malformed == 1
    table = status.format_table(gatherer)
    assert "store-1  record   42   yes    running  s1      adc     in   25.0k" in table
    assert "daq" in table and "no" in table
    assert status.parse_liveliness_key("microforce/_proc/x/h/notapid") is None
