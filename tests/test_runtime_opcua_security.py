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


def config(tmp: Path, port: int, name: str, *, cert: str = "client", password: str | None = None) -> Path:
    secret = 'password_env = "PIDPLUS_TEST_PW"' if password is None else f'password_file = "{name}.pw"'
    if password is not None:
        (tmp / f"{name}.pw").write_text(password + "\n")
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
[io.security]
policy = "Basic256Sha256"
mode = "SignAndEncrypt"
certificate = "{cert}.der"
private_key = "{cert}.key.pem"
[io.user]
name = "operator"
{secret}
[io.tags]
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
        for res in (ok, ok_file, wrong, stranger):
            assert PASSWORD not in res.stdout + res.stderr
    finally:
        srv.stop()
    assert PASSWORD not in "".join(srv.err)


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
    assert res.returncode == 1 and "io.security.certificate: client.der is not a file" in res.stderr
