"""OPC UA with Basic256Sha256 SignAndEncrypt, a self-signed server and client certificate made here,
and a user: the right password connects; a wrong password and an untrusted certificate are refused
with a clear one-line error; the password never appears in any output."""

from __future__ import annotations

import asyncio
import subprocess
from pathlib import Path

import pytest

pytest.importorskip("asyncua")

from test_runtime_network import CLI, ENV, Proc, free_port

# a secured OPC UA server and client, ~45 s: CI runs it (pytest -m slow)
pytestmark = pytest.mark.slow

PASSWORD = "c0rrect-h0rse"


def make_certificates(tmp: Path) -> None:
    from asyncua.crypto.cert_gen import setup_self_signed_certificate
    from cryptography.x509.oid import ExtendedKeyUsageOID

    async def gen() -> None:
        for name, use in (
            ("server", ExtendedKeyUsageOID.SERVER_AUTH),
            ("client", ExtendedKeyUsageOID.CLIENT_AUTH),
            ("stranger", ExtendedKeyUsageOID.CLIENT_AUTH),
        ):
            await setup_self_signed_certificate(
                tmp / f"{name}.key.pem",
                tmp / f"{name}.der",
                f"urn:pidplus:{name}",
                "localhost",
                [use],
                {"commonName": f"pidplus {name}"},
            )

    asyncio.run(gen())
    (tmp / "trusted").mkdir()
    (tmp / "trusted" / "client.der").write_bytes((tmp / "client.der").read_bytes())


def config(
    tmp: Path,
    port: int,
    name: str,
    *,
    cert: str = "client",
    password: str | None = None,
    pin: str = 'server_certificate = "server.der"',
    user: bool = True,
    security: bool = True,
) -> Path:
    secret = 'password_env = "PIDPLUS_TEST_PW"' if password is None else f'password_file = "{name}.pw"'
    if password is not None:
        (tmp / f"{name}.pw").write_text(password + "\n")
    sec = (
        f'[io.security]\npolicy = "Basic256Sha256"\nmode = "SignAndEncrypt"\ncertificate = "{cert}.der"\n'
        f'private_key = "{cert}.key.pem"\n{pin}\n'
        if security
        else ""
    )
    usr = f'[io.user]\nname = "operator"\n{secret}\n' if user else ""
    text = f"""[controller]
builtin = "reeling"
[loop]
dt = 0.5
safe_output = 0.0
setpoint = 600.0
status = false
[io]
backend = "opcua"
url = "opc.tcp://127.0.0.1:{port}"
{sec}{usr}[io.tags]
y = {{ node = "ns=2;s=Plant.y" }}
u = {{ node = "ns=2;s=Plant.u" }}
[safety]
y_range = [-100.0, 1500.0]
reaction = "hold"
"""
    path = tmp / f"{name}.toml"
    path.write_text(text)
    return path


def check(tmp: Path, cfg: Path) -> subprocess.CompletedProcess:
    env = {**ENV, "PIDPLUS_TEST_PW": PASSWORD}
    return subprocess.run(
        [*CLI, "run", "--check", str(cfg)], cwd=tmp, env=env, capture_output=True, text=True, timeout=120
    )


def test_secure_endpoint_user_and_certificate_checks(tmp_path):
    make_certificates(tmp_path)
    (tmp_path / "users.txt").write_text(f"operator:{PASSWORD}\n")
    port = free_port()
    srv = Proc(
        "serve-plant",
        "reeling",
        "--opcua",
        f"opc.tcp://127.0.0.1:{port}",
        "--cert",
        "server.der",
        "--key",
        "server.key.pem",
        "--trust",
        "trusted",
        "--users-file",
        "users.txt",
        cwd=tmp_path,
    )
    try:
        srv.wait_for("ready", timeout=90)
        ok = check(tmp_path, config(tmp_path, port, "ok"))  # password from the environment
        assert ok.returncode == 0, ok.stderr
        assert "connected" in ok.stdout
        ok_file = check(tmp_path, config(tmp_path, port, "okfile", password=PASSWORD))  # ... or from a file
        assert ok_file.returncode == 0, ok_file.stderr
        wrong = check(tmp_path, config(tmp_path, port, "wrong", password="guess"))
        assert wrong.returncode == 1
        assert wrong.stderr.strip().count("\n") == 0, wrong.stderr  # one line
        assert "user name or password refused" in wrong.stderr
        stranger = check(tmp_path, config(tmp_path, port, "stranger", cert="stranger"))
        assert stranger.returncode == 1
        assert "refused our certificate" in stranger.stderr and "BadCertificateUntrusted" in stranger.stderr
        # the server's certificate pinned to another one: a certificate mismatch, in one line
        other = check(tmp_path, config(tmp_path, port, "mitm", pin='server_certificate = "stranger.der"'))
        assert other.returncode == 1 and other.stderr.strip().count("\n") == 0, other.stderr
        assert "certificate mismatch" in other.stderr and "stranger.der" in other.stderr
        # the explicit, loud opt-out
        anyserver = check(tmp_path, config(tmp_path, port, "anyserver", pin="trust_any_server = true"))
        assert anyserver.returncode == 0, anyserver.stderr
        assert "WARNING: io.security.trust_any_server = true" in anyserver.stderr
        assert "NOT authenticated" in anyserver.stderr
        # users configured: an anonymous session (no io.user) is refused, so it cannot write
        anon = check(tmp_path, config(tmp_path, port, "anon", user=False))
        assert anon.returncode == 1 and anon.stderr.strip().count("\n") == 0, anon.stderr
        for res in (ok, ok_file, wrong, stranger, other, anyserver, anon):
            assert PASSWORD not in res.stdout + res.stderr
    finally:
        srv.stop()
    assert PASSWORD not in "".join(srv.err)
    assert any("writable: the nodes Plant.{u, heartbeat" in line and "authenticated users only" in line
               for line in srv.err), srv.err


def test_missing_password_source_is_a_config_error(tmp_path):
    cfg = config(tmp_path, 4840, "nopw")
    env = {k: v for k, v in ENV.items() if k != "PIDPLUS_TEST_PW"}
    res = subprocess.run(
        [*CLI, "run", "--check", str(cfg)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 1 and "PIDPLUS_TEST_PW is not set" in res.stderr
    (tmp_path / "nopw.pw").write_text("x\n")
    cfg.write_text(cfg.read_text().replace('password_env = "PIDPLUS_TEST_PW"', 'password_file = "nopw.pw"'))
    res = subprocess.run(
        [*CLI, "run", "--check", str(cfg)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 1 and "io.security.certificate: " in res.stderr
    assert "client.der is not a file" in res.stderr


def run_check(tmp: Path, cfg: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*CLI, "run", "--check", str(cfg)], cwd=tmp, env=ENV, capture_output=True, text=True, timeout=60
    )


def test_unpinned_server_and_cleartext_password_are_refused_in_one_line(tmp_path):
    """Issue #20: without server_certificate the client accepted any server under SignAndEncrypt; a
    password without io.security went over the wire verbatim. Both are configuration errors now."""
    res = run_check(tmp_path, config(tmp_path, 4840, "unpinned", pin=""))
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 1 and len(lines) == 1, res.stderr
    assert "server_certificate" in lines[0] and "trust_any_server = true" in lines[0]
    res = run_check(tmp_path, config(tmp_path, 4840, "plain", security=False, password="x"))
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 1 and len(lines) == 1, res.stderr
    assert "cleartext" in lines[0] and "allow_plaintext_password = true" in lines[0]
    cfg = config(tmp_path, 4840, "plain2", security=False, password="x")
    cfg.write_text(cfg.read_text().replace('url = "', 'allow_plaintext_password = true\nurl = "'))
    res = run_check(tmp_path, cfg)  # accepted (no server here: a connection error), loudly
    assert "WARNING: io.allow_plaintext_password = true" in res.stderr and "CLEARTEXT" in res.stderr


def test_serve_plant_with_a_certificate_needs_trust_and_users_need_a_certificate(tmp_path):
    make_certificates(tmp_path)
    (tmp_path / "users.txt").write_text("operator:pw\n")
    base = [*CLI, "serve-plant", "reeling", "--opcua", "opc.tcp://127.0.0.1:4999"]
    for extra, why in (
        (["--cert", "server.der", "--key", "server.key.pem"], "--trust-any-client"),
        (["--users-file", "users.txt"], "cleartext"),
    ):
        res = subprocess.run(
            [*base, *extra], cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=60
        )
        assert res.returncode == 2 and why in res.stderr and len(res.stderr.strip().splitlines()) == 1, (
            res.stderr
        )
