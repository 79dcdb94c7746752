"""A server started with ``--tls-cert/--tls-key`` (a certificate made here) serves a client
given ``tls_root_cert`` and refuses a plaintext one."""

from __future__ import annotations

import datetime
import ipaddress
from collections.abc import Iterator
from pathlib import Path

import grpc
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from stance.client import Client, LocalServer, StanceError
from stance.v1 import stance_pb2 as pb


def self_signed(directory: Path) -> tuple[Path, Path]:
    """A self-signed certificate for localhost and 127.0.0.1, and its key, as PEM files."""
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")])
    now = datetime.datetime.now(datetime.timezone.utc)
    names = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .sign(key, hashes.SHA256())
    )
    cert_path, key_path = directory / "cert.pem", directory / "key.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )
    return cert_path, key_path


@pytest.fixture
def tls_server(tmp_path: Path) -> Iterator[tuple[LocalServer, Path]]:
    cert, key = self_signed(tmp_path)
    server = LocalServer(
        transport="tcp", extra_args=["--tls-cert", str(cert), "--tls-key", str(key)]
    )
    yield server, cert
    server.stop()


def test_a_client_trusting_the_certificate_is_served(
    tls_server: tuple[LocalServer, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    server, cert = tls_server
    port = server.address.rsplit(":", 1)[1]
    for address, root in [(server.address, str(cert)), (f"localhost:{port}", cert.read_bytes())]:
        with Client(address, tls_root_cert=root) as client:
            robots = client.call("ListRobots", pb.ListRobotsRequest()).robots
            assert [r.name for r in robots] == ["hopper", "biped"]
            created = client.call(
                "CreateBatch", pb.CreateBatchRequest(robot=pb.ROBOT_HOPPER, num_envs=2)
            )
            assert created.num_envs == 2
    # STANCE_TLS_ROOT_CERT names the file when no tls_root_cert is given.
    monkeypatch.setenv("STANCE_TLS_ROOT_CERT", str(cert))
    with Client(server.address) as client:
        assert len(client.call("ListRobots", pb.ListRobotsRequest()).robots) == 2


def test_plaintext_and_untrusting_clients_are_refused(
    tls_server: tuple[LocalServer, Path], tmp_path: Path
) -> None:
    server, _ = tls_server
    with pytest.raises(StanceError) as plaintext:
        Client(server.address, connect_timeout=1.0)
    assert plaintext.value.code == grpc.StatusCode.UNAVAILABLE
    other = tmp_path / "other"
    other.mkdir()
    other_cert, _ = self_signed(other)
    with pytest.raises(StanceError) as untrusting:
        Client(server.address, connect_timeout=1.0, tls_root_cert=other_cert.read_bytes())
    assert untrusting.value.code == grpc.StatusCode.UNAVAILABLE


def test_tls_over_a_unix_socket_checks_the_certificate_against_localhost(tmp_path: Path) -> None:
    cert, key = self_signed(tmp_path)
    server = LocalServer(
        transport="unix", extra_args=["--tls-cert", str(cert), "--tls-key", str(key)]
    )
    try:
        assert server.address.startswith("unix:")
        with Client(server.address, tls_root_cert=cert) as client:
            assert len(client.call("ListRobots", pb.ListRobotsRequest()).robots) == 2
        with pytest.raises(StanceError) as plaintext:
            Client(server.address, connect_timeout=1.0)
        assert plaintext.value.code == grpc.StatusCode.UNAVAILABLE
    finally:
        server.stop()
