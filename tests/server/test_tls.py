"""TLS: `--ssl-certfile/--ssl-keyfile` serve https and wss with a real certificate; plain http is refused."""

from __future__ import annotations

import base64
import datetime as dt
import ipaddress
import os
import socket
import ssl
from pathlib import Path

import httpx
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID
from server_harness import ServerProcess
from uss_client import protocol as P


def write_self_signed(folder: Path) -> tuple[Path, Path]:
    """A certificate for 127.0.0.1, valid for a day, and its key, as PEM files."""
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "uss-serve test")])
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), False)
        .sign(key, hashes.SHA256())
    )
    cert_path, key_path = folder / "cert.pem", folder / "key.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    return cert_path, key_path


@pytest.fixture(scope="module")
def tls_server(tmp_path_factory: pytest.TempPathFactory):
    cert, key = write_self_signed(tmp_path_factory.mktemp("tls"))
    with ServerProcess("--ssl-certfile", str(cert), "--ssl-keyfile", str(key)) as server:
        yield server, cert


def test_https_and_wss_work_with_the_certificate(tls_server) -> None:
    server, cert = tls_server
    assert "https://" in server.ready_line and "wss://" in server.ready_line
    url = f"https://{server.host}:{server.port}"
    context = ssl.create_default_context(cafile=str(cert))
    reply = httpx.get(f"{url}/v2/health/ready", verify=context, timeout=30)
    assert reply.status_code == 200
    # The WebSocket upgrade over TLS, by hand on a socket with a deadline (websockets' sync client could wait
    # forever on its reader thread when a TLS handshake failed): 101, then the server's binary metadata frame.
    key = base64.b64encode(os.urandom(16)).decode()
    upgrade = (
        f"GET {P.WS_PATH} HTTP/1.1\r\nHost: {server.host}:{server.port}\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    with socket.create_connection((server.host, server.port), timeout=30) as raw:
        with context.wrap_socket(raw, server_hostname=server.host) as tls:
            tls.sendall(upgrade.encode())
            data = b""
            while b"\r\n\r\n" not in data or len(data.split(b"\r\n\r\n", 1)[1]) < 2:
                chunk = tls.recv(65536)
                assert chunk, f"connection closed during the upgrade: {data[:200]!r}"
                data += chunk
    head, frames = data.split(b"\r\n\r\n", 1)
    assert head.startswith(b"HTTP/1.1 101"), head[:200]
    assert frames[0] == 0x82, f"expected a final binary frame (the metadata), got opcode byte {frames[0]:#x}"


def test_plain_http_and_untrusted_clients_are_refused(tls_server) -> None:
    server, _ = tls_server
    with pytest.raises(httpx.HTTPError):
        httpx.get(f"http://{server.host}:{server.port}/v2/health/live", timeout=10)
    with pytest.raises(httpx.ConnectError):  # the default trust store does not know the self-signed cert
        httpx.get(f"https://{server.host}:{server.port}/v2/health/live", timeout=10)
