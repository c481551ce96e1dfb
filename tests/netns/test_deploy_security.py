"""deploy/'s TLS, mutual-TLS, user/password and access-control configs hold across hosts, on
zenohd and on microforce router alike: the wrong client is refused, the wrong put dropped."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from tests.conftest import PYTHON, ROOT, wait_until
from tests.netns.conftest import PROBE, Lab
from tests.netns.test_status_netns import start_router

pytestmark = pytest.mark.netns
ROUTERS = ["microforce", "zenohd"]
USERS = {"acquisition": "acq-pw-1", "estimator": "est-pw-2", "recorder": "rec-pw-3"}


def make_certs(out: Path, router_address: str) -> Path:
    subprocess.run(
        ["bash", str(ROOT / "deploy" / "make-dev-certs.sh"), "-o", str(out),
         "--router-name", router_address, "acquisition", "estimator", "recorder"],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    return out


def deploy_config(
    name: str,
    tmp: Path,
    *,
    router_address: str,
    certs: Path | None = None,
    users: Path | None = None,
    replace: dict[str, str] | None = None,
    out_name: str | None = None,
) -> Path:
    """A deploy/ config as shipped, with only its site-specific parts filled in."""
    text = (ROOT / "deploy" / name).read_text()
    substitutions = {
        "ROUTER_HOST": router_address,
        # Refusals show as connect timeouts: keep the tests' ones short.
        "timeout_ms: { client: 10000 }": "timeout_ms: { client: 2500 }",
        **(replace or {}),
    }
    if certs is not None:
        substitutions["/etc/microforce/certs"] = str(certs)
    if users is not None:
        substitutions["/etc/microforce/users.txt"] = str(users)
    for old, new in substitutions.items():
        assert old in text or old.startswith("timeout_ms") or old == "ROUTER_HOST", (name, old)
        text = text.replace(old, new)
    path = tmp / (out_name or name)
    path.write_text(text)
    return path


def probe_open(lab: Lab, host: str, config: Path) -> subprocess.CompletedProcess[str]:
    return lab.run(host, [*PROBE, "open", "--zenoh-config", str(config)], timeout_secs=30)


@pytest.mark.parametrize("router_kind", ROUTERS)
def test_mtls_refuses_clients_without_the_lab_ca_or_a_certificate(
    lab: Lab, router_kind: str, tmp_path: Path
) -> None:
    router = lab.add_host("router")
    lab.add_host("daq")
    certs = make_certs(tmp_path / "certs", router.address)
    other_ca = make_certs(tmp_path / "other", router.address)
    config = deploy_config("router-mtls.json5", tmp_path, router_address="", certs=certs)
    start_router(lab, router_kind, config)
    kw = {"router_address": router.address}

    good = deploy_config("client-mtls.json5", tmp_path, certs=certs, **kw)
    result = probe_open(lab, "daq", good)
    assert result.returncode == 0, result.stderr

    ca_only = deploy_config("client-tls.json5", tmp_path, certs=certs, **kw)
    result = probe_open(lab, "daq", ca_only)
    assert result.returncode == 1, result.stdout  # refused: a runtime failure
    assert "check the CA, the certificate" in result.stderr

    foreign = deploy_config(
        "client-mtls.json5", tmp_path, certs=other_ca, out_name="foreign.json5", **kw
    )
    result = probe_open(lab, "daq", foreign)
    assert result.returncode == 1, result.stdout  # refused: a runtime failure


@pytest.mark.parametrize("router_kind", ROUTERS)
def test_tls_client_needs_the_lab_ca(lab: Lab, router_kind: str, tmp_path: Path) -> None:
    router = lab.add_host("router")
    lab.add_host("daq")
    certs = make_certs(tmp_path / "certs", router.address)
    config = deploy_config("router-tls.json5", tmp_path, router_address="", certs=certs)
    start_router(lab, router_kind, config)
    kw = {"router_address": router.address}
    good = deploy_config("client-tls.json5", tmp_path, certs=certs, **kw)
    result = probe_open(lab, "daq", good)
    assert result.returncode == 0, result.stderr
    no_ca = deploy_config(
        "client-tls.json5",
        tmp_path,
        out_name="no-ca.json5",
        replace={'root_ca_certificate: "/etc/microforce/certs/ca.pem",': ""},
        **kw,
    )
    result = probe_open(lab, "daq", no_ca)
    assert result.returncode == 1, result.stdout  # refused: a runtime failure


def _user_config(lab: Lab, tmp: Path, user: str, password: str) -> Path:
    return deploy_config(
        "client-userpass.json5",
        tmp,
        router_address=lab.hosts["router"].address,
        replace={'user: "acquisition"': f'user: "{user}"', '"change-me"': f'"{password}"'},
        out_name=f"client-{user}-{password}.json5",
    )


def _cert_config(lab: Lab, tmp: Path, certs: Path, role: str) -> Path:
    return deploy_config(
        "client-mtls.json5",
        tmp,
        router_address=lab.hosts["router"].address,
        certs=certs,
        replace={"acquisition.pem": f"{role}.pem", "acquisition.key": f"{role}.key"},
        out_name=f"client-{role}.json5",
    )


@pytest.mark.parametrize("router_kind", ROUTERS)
@pytest.mark.parametrize("subject", ["username", "certificate-cn"])
def test_acl_drops_data_from_the_wrong_host_and_a_wrong_password_is_refused(
    lab: Lab, router_kind: str, subject: str, tmp_path: Path
) -> None:
    for name in ("router", "daq", "compute", "storage"):
        lab.add_host(name)
    if subject == "username":
        users = tmp_path / "users.txt"
        users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
        users.chmod(0o600)
        config = deploy_config("router-acl.json5", tmp_path, router_address="", users=users)
        start_router(lab, router_kind, config)
        acq = _user_config(lab, tmp_path, "acquisition", USERS["acquisition"])
        est = _user_config(lab, tmp_path, "estimator", USERS["estimator"])
        rec = _user_config(lab, tmp_path, "recorder", USERS["recorder"])
        wrong = probe_open(lab, "daq", _user_config(lab, tmp_path, "acquisition", "not-it"))
        assert wrong.returncode == 1, wrong.stdout  # refused: a runtime failure
        assert "password" in wrong.stderr
    else:
        certs = make_certs(tmp_path / "certs", lab.hosts["router"].address)
        config = deploy_config("router-acl-mtls.json5", tmp_path, router_address="", certs=certs)
        start_router(lab, router_kind, config)
        acq, est, rec = (_cert_config(lab, tmp_path, certs, role)
                         for role in ("acquisition", "estimator", "recorder"))  # fmt: skip

    received = tmp_path / "received.txt"
    sub = lab.start_argv(
        "storage",
        [*PROBE, "sub", "microforce/s1/*", "--out", str(received), "--zenoh-config", str(rec)],
        label="sub",
    )
    wait_until(lambda: "ready" in sub.stdout() or sub.popen.poll() is not None, 20, "sub")
    assert sub.popen.poll() is None, sub.stderr()

    def put(host: str, config: Path, key: str, tag: int) -> None:
        argv = [*PROBE, "put", key, "--count", "20", "--tag", str(tag), "--zenoh-config"]
        result = lab.run(host, [*argv, str(config)], timeout_secs=30)
        assert result.returncode == 0, result.stderr
        assert "no router answered" not in result.stderr  # the ACL lets flush ask the router

    # The forbidden puts go first (each flushed to the router), then the allowed ones: had
    # the router passed the first, they would be in the file before the second.
    put("compute", est, "microforce/s1/adc", 2)
    put("daq", acq, "microforce/s1/force", 1)
    put("daq", acq, "microforce/s1/adc", 1)
    put("compute", est, "microforce/s1/force", 2)

    def lines() -> list[list[str]]:
        return [line.split() for line in received.read_text().splitlines()]

    wait_until(lambda: len(lines()) >= 40, 20, "the allowed frames")
    got = {(key.rsplit("/", 1)[1], float(tag)) for key, _seq, tag, _t in lines()}
    assert got == {("adc", 1.0), ("force", 2.0)}, got
    assert sub.stop() == 0, sub.stderr()
    assert PYTHON  # the probes ran with this interpreter
