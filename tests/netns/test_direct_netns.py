"""The direct (low-latency) topology across hosts (deploy/deployment-direct*.toml): acquire and
the estimator linked as Zenoh peers, a controller linked to the estimator, the router serving
the recorder and status.

- every force frame reaches the controller exactly once (it is linked to the estimator and
  to the router: no duplicates), none is lost, and the recorder gets every stream whole;
- the live path is direct: with the router killed, force frames keep reaching the controller
  with no gap;
- secured (mutual TLS + CN access control, or passwords + user-name access control): a host
  whose certificate (or user) may not publish adc cannot put adc into the estimator over a
  direct link, while acquisition's can; a host without credentials cannot link at all.
"""

from __future__ import annotations

import json
import signal
import subprocess
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import ROOT, Proc, wait_until
from tests.netns.conftest import PROBE, Lab
from tests.netns.test_deploy_security import USERS, deploy_config
from tests.netns.test_pipeline_netns import recorded_seqs, status, stop, streams_of
from tests.netns.test_status_netns import start_router

pytestmark = pytest.mark.netns
HOSTS = ("router", "daq", "compute", "ops", "storage")
ESTIMATOR_PORT = 7448


def write_deployment(lab: Lab, tmp: Path, *, seconds: float) -> Path:
    """deploy/deployment-direct.toml with the lab's addresses, acquire ending by itself."""
    text = (ROOT / "deploy" / "deployment-direct.toml").read_text()
    documented = {"router": "192.0.2.10", "daq": "192.0.2.11", "compute": "192.0.2.12",
                  "storage": "192.0.2.13"}  # fmt: skip
    for name, address in documented.items():
        assert f'"{address}"' in text, address
        text = text.replace(f'"{address}"', f'"{lab.hosts[name].address}"')
    text = text.replace('"/var/lib/microforce/s1.mcap"', json.dumps(str(tmp / "run.mcap")))
    text = text.replace('"router-lab.json5"', json.dumps(str(ROOT / "deploy" / "router-lab.json5")))
    old = '"--frame-ms", "1"]'
    assert old in text
    text = text.replace(old, f'"--frame-ms", "1", "--seed", "7", "--duration", "{seconds}"]')
    path = tmp / "deployment-direct.toml"
    path.write_text(text)
    return path


def controller(lab: Lab, out: Path, *network: str) -> Proc:
    """A controller on host ops: a peer subscribed to force, one line per frame in `out`."""
    proc = lab.start_argv(
        "ops", [*PROBE, "sub", "microforce/*/force", "--out", str(out), *network], label="ctl"
    )
    wait_until(lambda: "ready" in proc.stdout() or proc.popen.poll() is not None, 20, "ctl")
    assert proc.popen.poll() is None, proc.stderr()
    return proc


def lines(path: Path) -> list[list[str]]:
    return [line.split() for line in path.read_text().splitlines()] if path.exists() else []


def start_direct(lab: Lab, tmp: Path, *, seconds: float, router: str) -> dict[str, Proc]:
    for name in HOSTS:
        lab.add_host(name)
    deployment = write_deployment(lab, tmp, seconds=seconds)
    procs = {}
    if router == "launch":
        procs["router"] = lab.start("router", "launch", str(deployment), "--host", "router")
    else:  # a bare router, to be killed outright (launch would restart it)
        procs["router"] = lab.start(
            "router", "router", "--zenoh-config", str(ROOT / "deploy" / "router-lab.json5")
        )
    lab.wait_port("router", lab.hosts["router"].address, 7447, procs["router"])
    for host in ("storage", "compute"):
        procs[host] = lab.start(host, "launch", str(deployment), "--host", host)
    estimator = lab.hosts["compute"].address
    wait_until(
        lambda: lab.port_open("ops", estimator, ESTIMATOR_PORT), 40, "the estimator's listener"
    )

    def consumers_ready() -> bool:
        alive = {p["process"] for p in status(lab, "ops")["processes"] if p["alive"]}
        return alive >= {"estimate", "record"}

    wait_until(consumers_ready, 40, "estimate and record alive in status")
    return procs


def test_direct_links_deliver_every_force_frame_once_and_the_recorder_gets_every_stream(
    lab: Lab, tmp_path: Path
) -> None:
    n_frames = 3000  # 3 s of 1 ms frames
    procs = start_direct(lab, tmp_path, seconds=3, router="launch")
    router = f"tcp/{lab.hosts['router'].address}:7447"
    estimator = f"tcp/{lab.hosts['compute'].address}:{ESTIMATOR_PORT}"
    got = tmp_path / "controller.txt"
    # Linked both ways: to the estimator directly and to the router, which also routes the
    # force frames (to the recorder): a duplicate would show as a seq received twice.
    ctl = controller(lab, got, "--mode", "peer", "--connect", estimator, "--connect", router)
    procs["daq"] = lab.start("daq", "launch", str(tmp_path / "deployment-direct.toml"),
                             "--host", "daq")  # fmt: skip
    assert procs["daq"].wait(60) == 0, procs["daq"].stderr()  # acquire ended by itself

    def drained() -> bool:
        rec = streams_of(status(lab, "ops"), "record")
        done = all(rec.get(s, {}).get("last_seq") == n_frames - 1 for s in ("adc", "force"))
        return done and len(lines(got)) >= n_frames

    wait_until(drained, 30, "the recorder and the controller to receive the last frame")
    est = streams_of(status(lab, "ops"), "estimate")
    assert est["adc"]["frames"] == n_frames and est["adc"]["lost_frames"] == 0, est["adc"]
    assert ctl.stop() == 0, ctl.stderr()
    stop(procs["storage"])
    stop(procs["compute"])
    assert [int(row[1]) for row in lines(got)] == list(range(n_frames))
    seqs = recorded_seqs(tmp_path / "run.mcap")
    for stream in ("adc", "truth", "deflection", "force"):
        assert seqs.get(stream) == list(range(n_frames)), (stream, len(seqs.get(stream, [])))


def test_the_direct_live_path_carries_on_while_the_router_is_down(lab: Lab, tmp_path: Path) -> None:
    n_frames = 8000  # 8 s of 1 ms frames
    procs = start_direct(lab, tmp_path, seconds=8, router="bare")
    estimator = f"tcp/{lab.hosts['compute'].address}:{ESTIMATOR_PORT}"
    got = tmp_path / "controller.txt"
    ctl = controller(lab, got, "--mode", "peer", "--connect", estimator)  # the estimator only
    procs["daq"] = lab.start("daq", "launch", str(tmp_path / "deployment-direct.toml"),
                             "--host", "daq")  # fmt: skip
    wait_until(lambda: len(lines(got)) > 1000, 30, "force frames at the controller")
    procs["router"].stop(signal.SIGKILL)
    router = lab.hosts["router"].address
    wait_until(lambda: not lab.port_open("ops", router, 7447), 10, "the router gone")
    during = len(lines(got))
    wait_until(lambda: len(lines(got)) > during + 1000, 30, "force frames with no router")
    assert procs["daq"].wait(60) == 0, procs["daq"].stderr()
    wait_until(lambda: len(lines(got)) >= n_frames, 30, "the last force frame")
    assert ctl.stop() == 0, ctl.stderr()
    stop(procs["compute"])
    assert [int(row[1]) for row in lines(got)] == list(range(n_frames))


def _certs(lab: Lab, out: Path) -> Path:
    subprocess.run(
        ["bash", str(ROOT / "deploy" / "make-dev-certs.sh"), "-o", str(out),
         "--router-name", lab.hosts["router"].address,
         "--listen-name", f"estimator={lab.hosts['compute'].address}",
         "acquisition", "estimator", "recorder", "controller"],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    return out


def _secured(lab: Lab, tmp: Path, subject: str) -> dict[str, Path]:
    """The configs of a secured direct deployment, as shipped with the lab's addresses: the
    router's, the estimator's, a client's for `status`, and a peer config per role:
    acquisition, controller, rogue (a host whose certificate or user may not publish adc)
    and anonymous (no credentials)."""
    router_address = lab.hosts["router"].address
    hosts = {"ESTIMATOR_HOST": lab.hosts["compute"].address}
    if subject == "certificate-cn":
        certs = _certs(lab, tmp / "certs")
        kw: dict[str, Any] = {"router_address": router_address, "certs": certs}
        router = deploy_config("router-acl-mtls.json5", tmp, router_address="", certs=certs)
        est = deploy_config("peer-estimator-acl-mtls.json5", tmp, replace=hosts, **kw)

        def peer(role: str, extra: dict[str, str] | None = None) -> Path:
            replace = {**hosts, "acquisition.": f"{role}.", **(extra or {})}
            return deploy_config("peer-acquisition-mtls.json5", tmp, replace=replace,
                                 out_name=f"peer-{role}.json5", **kw)  # fmt: skip

        status_config = deploy_config(
            "client-mtls.json5", tmp, replace={"acquisition.": "recorder."},
            out_name="client-recorder.json5", **kw,
        )  # fmt: skip
        anonymous = peer("anonymous", {
            "enable_mtls: true,": "enable_mtls: false,",
            'connect_certificate: "/etc/microforce/certs/anonymous.pem",': "",
            'connect_private_key: "/etc/microforce/certs/anonymous.key",': "",
        })  # fmt: skip
        return {"router": router, "estimator": est, "status": status_config,
                "acquisition": peer("acquisition"), "controller": peer("controller"),
                "rogue": peer("recorder"), "anonymous": anonymous}  # fmt: skip
    users = tmp / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    users.chmod(0o600)
    peer_users = tmp / "peer-users.txt"
    peer_users.write_text(f"acquisition:{USERS['acquisition']}\ncontroller:ctl-pw-4\n"
                          f"recorder:{USERS['recorder']}\n")  # fmt: skip
    peer_users.chmod(0o600)
    router = deploy_config("router-acl.json5", tmp, router_address="", users=users)
    est = deploy_config(
        "peer-estimator-acl.json5", tmp, router_address=router_address,
        replace={**hosts, "/etc/microforce/peer-users.txt": str(peer_users),
                 '"change-me"': f'"{USERS["estimator"]}"'},
    )  # fmt: skip

    def user(name: str, password: str) -> Path:
        return deploy_config(
            "client-userpass.json5", tmp, router_address=router_address,
            replace={'user: "acquisition"': f'user: "{name}"', '"change-me"': f'"{password}"'},
            out_name=f"user-{name}-{password}.json5",
        )  # fmt: skip

    return {"router": router, "estimator": est, "status": user("recorder", USERS["recorder"]),
            "acquisition": user("acquisition", USERS["acquisition"]),
            "controller": user("controller", "ctl-pw-4"),
            "rogue": user("recorder", USERS["recorder"]),
            "anonymous": user("acquisition", "not-it")}  # fmt: skip


@pytest.mark.parametrize("subject", ["certificate-cn", "username"])
def test_a_direct_link_cannot_bypass_the_access_control(
    lab: Lab, tmp_path: Path, subject: str
) -> None:
    for name in ("router", "daq", "compute", "ops", "rogue"):
        lab.add_host(name)
    configs = _secured(lab, tmp_path, subject)
    start_router(lab, "microforce", configs["router"])
    proto = "tls" if subject == "certificate-cn" else "tcp"
    router = f"{proto}/{lab.hosts['router'].address}:7447"
    estimator = f"{proto}/{lab.hosts['compute'].address}:{ESTIMATOR_PORT}"
    est = lab.start("compute", "estimate", "--sensor", "*", "--zenoh-config",
                    str(configs["estimator"]), "--mode", "peer", "--listen", estimator,
                    "--connect", router)  # fmt: skip
    lab.wait_port("ops", lab.hosts["compute"].address, ESTIMATOR_PORT, est)
    got = tmp_path / "controller.txt"
    ctl = controller(lab, got, "--zenoh-config", str(configs["controller"]), "--mode", "peer",
                     "--connect", estimator)  # fmt: skip
    acquire = lab.start("daq", "acquire", "--sensor", "s1", "--frame-ms", "10",
                        "--zenoh-config", str(configs["acquisition"]), "--mode", "peer",
                        "--connect", router, "--connect", estimator)  # fmt: skip
    wait_until(lambda: len(lines(got)) >= 50, 40, "s1's force frames at the controller")

    # No credentials: no link to the estimator at all.
    anonymous = lab.run("rogue", [*PROBE, "peers", "--secs", "4", "--zenoh-config",
                                  str(configs["anonymous"]), "--mode", "peer",
                                  "--connect", estimator])  # fmt: skip
    assert anonymous.returncode == 1 and "peers 0" in anonymous.stdout, anonymous.stdout

    def put(role: str, sensor: str) -> None:
        argv = [*PROBE, "put", f"microforce/{sensor}/adc", "--count", "20", "--zenoh-config",
                str(configs[role]), "--mode", "peer", "--connect", estimator]  # fmt: skip
        result = lab.run("rogue", argv, timeout_secs=40)
        assert result.returncode == 0, result.stderr

    # The forbidden put first; its flush returns once the estimator's admin space answered
    # behind it on the same link. Then the allowed one: had the first passed, the
    # estimator would have taken in sensor s9 before s8.
    put("rogue", "s9")
    put("acquisition", "s8")

    def sensors_seen() -> set[str] | None:
        data = _status(lab, configs)
        seen = {s["sensor"] for p in data["processes"] if p["process"] == "estimate"
                for s in p["status"]}  # fmt: skip
        return seen if "s8" in seen else None

    seen = wait_until(sensors_seen, 30, "the allowed put's sensor s8 in the estimator's status")
    assert "s9" not in seen, seen
    assert not [row for row in lines(got) if row[0] == "microforce/s9/force"]
    for proc in (ctl, acquire, est):
        assert proc.popen.poll() is None, proc.stderr()


def _status(lab: Lab, configs: dict[str, Path]) -> dict[str, Any]:
    """`microforce status --json` from host ops, a client of the secured router."""
    result = lab.microforce("ops", "status", "--json", "--wait-secs", "1.5", "--zenoh-config",
                            str(configs["status"]))  # fmt: skip
    assert result.returncode == 0, result.stderr
    data: dict[str, Any] = json.loads(result.stdout)
    return data
