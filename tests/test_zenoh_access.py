"""Zenoh access control with the example configs of config/zenoh/ (real sessions on free
ports): a publisher without credentials, or with a certificate the daemon's CA did not sign,
cannot put a detection into the daemon's feed; one with them can."""

from __future__ import annotations

import datetime
import json
import time
from pathlib import Path

import pytest
import zenoh

from smpc_offboard.contracts import wire
from smpc_offboard.contracts.types import Detection
from smpc_offboard.core.tracking.tracker import ObstacleTracker
from smpc_offboard.io.zenoh_feed import ObstacleFeed, make_config
from tools.procs import REPO_ROOT, free_tcp_port, wait_until

pytestmark = pytest.mark.loopback
CONF = REPO_ROOT / "config" / "zenoh"


def _config(name: str, **keys: object) -> zenoh.Config:
    """An example config file with some keys replaced (ports, paths)."""
    c = zenoh.Config.from_file(str(CONF / name))
    for k, v in keys.items():
        c.insert_json5(k, json.dumps(v))
    return c




def _detection(oid: str) -> bytes:
    return wire.encode_detection(Detection(oid, time.time(), [1.0, 2.0], 1.0))


def _try_inject(cfg: zenoh.Config, oid: str, n: int = 20) -> bool:
    """Open a client with this config and publish n detections; False if it cannot open."""
    try:
        s = zenoh.open(cfg)
    except zenoh.ZError:
        return False
    try:
        pub = s.declare_publisher(f"smpc/obstacles/{oid}/detection")
        for _ in range(n):
            pub.put(_detection(oid))
            time.sleep(0.01)
    finally:
        s.close()
    return True


def _run(daemon_cfg: zenoh.Config, good: zenoh.Config, bad: dict[str, zenoh.Config]) -> None:
    session = zenoh.open(daemon_cfg)
    feed = ObstacleFeed(session, ObstacleTracker())
    feed.start()
    try:
        for name, cfg in bad.items():
            _try_inject(cfg, f"evil-{name}")
        # the positive control: the credentialed publisher gets through (publishing until the
        # feed has it, so that it is not a race with the subscription's declaration)
        s = zenoh.open(good)
        pub = s.declare_publisher("smpc/obstacles/good/detection")
        deadline = time.monotonic() + 15.0
        while "good" not in feed.stats.last_stamp:
            assert time.monotonic() < deadline, "the credentialed publisher never got through"
            pub.put(_detection("good"))
            time.sleep(0.05)
        # the bad ones published before it: had any got in, it would be there by now
        wait_until(lambda: feed.stats.accepted >= 1, 1.0, "accepted")
        s.close()
        ids = set(feed.stats.last_stamp)
        assert ids == {"good"}, ids
        assert feed.stats.received == feed.stats.accepted  # nothing evil even reached the decoder
    finally:
        feed.stop()
        session.close()


def test_user_password_keeps_out_a_publisher_without_credentials(tmp_path: Path) -> None:
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    daemon = _config("daemon-usrpwd.json5", **{"listen/endpoints": [ep],
                                               "transport/auth/usrpwd/dictionary_file": str(CONF / "credentials.txt")})
    good = _config("publisher-usrpwd.json5", **{"connect/endpoints": [ep], "connect/timeout_ms": 5000})
    wrong = _config("publisher-usrpwd.json5", **{"connect/endpoints": [ep], "connect/timeout_ms": 3000,
                                                 "transport/auth/usrpwd/password": "guess"})
    none = make_config("client", connect=[ep], connect_timeout_s=3.0)
    _run(daemon, good, {"no-credentials": none, "wrong-password": wrong})


def _certs(d: Path) -> dict[str, Path]:
    """A CA, the daemon's certificate (localhost), a publisher's, and a stranger's from
    another CA: throw-away EC P-256 keys."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.UTC)
    out: dict[str, Path] = {}

    def write(name: str, key: ec.EllipticCurvePrivateKey, cert: x509.Certificate) -> None:
        (d / f"{name}-key.pem").write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                                              serialization.PrivateFormat.PKCS8,
                                                              serialization.NoEncryption()))
        (d / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        out[name], out[f"{name}-key"] = d / f"{name}.pem", d / f"{name}-key.pem"

    def ca(name: str) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
        key = ec.generate_private_key(ec.SECP256R1())
        subj = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
        cert = (x509.CertificateBuilder().subject_name(subj).issuer_name(subj).public_key(key.public_key())
                .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(days=1))
                .not_valid_after(now + datetime.timedelta(days=2))
                .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                             content_commitment=False, key_encipherment=False,
                                             data_encipherment=False, key_agreement=False, encipher_only=False,
                                             decipher_only=False), critical=True)
                .sign(key, hashes.SHA256()))
        write(name, key, cert)
        return key, cert

    def leaf(name: str, issuer: tuple[ec.EllipticCurvePrivateKey, x509.Certificate]) -> None:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")]))
                .issuer_name(issuer[1].subject).public_key(key.public_key())
                .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(days=1))
                .not_valid_after(now + datetime.timedelta(days=2))
                .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost")]), critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(issuer[0], hashes.SHA256()))
        write(name, key, cert)

    the_ca = ca("ca")
    leaf("daemon", the_ca)
    leaf("publisher", the_ca)
    leaf("stranger", ca("other-ca"))
    return out


def test_mutual_tls_keeps_out_a_publisher_the_ca_did_not_sign(tmp_path: Path) -> None:
    c = _certs(tmp_path)
    ep = f"tls/localhost:{free_tcp_port()}"
    tls = "transport/link/tls/"
    daemon = _config("daemon-mtls.json5", **{"listen/endpoints": [ep], tls + "root_ca_certificate": str(c["ca"]),
                                             tls + "listen_private_key": str(c["daemon-key"]),
                                             tls + "listen_certificate": str(c["daemon"])})

    def client(cert: str | None, ca: str = "ca") -> zenoh.Config:
        keys: dict[str, object] = {"connect/endpoints": [ep], "connect/timeout_ms": 3000,
                                   tls + "root_ca_certificate": str(c[ca])}
        if cert is not None:
            keys |= {tls + "connect_private_key": str(c[f"{cert}-key"]), tls + "connect_certificate": str(c[cert])}
        cfg = _config("publisher-mtls.json5", **keys)
        if cert is None:  # no client certificate at all
            cfg.insert_json5(tls + "connect_private_key", "null")
            cfg.insert_json5(tls + "connect_certificate", "null")
        return cfg

    good = client("publisher")
    good.insert_json5("connect/timeout_ms", "5000")
    plain = make_config("client", connect=[ep.replace("tls/localhost", "tcp/127.0.0.1")], connect_timeout_s=3.0)
    _run(daemon, good, {"stranger-cert": client("stranger"), "no-cert": client(None), "plain-tcp": plain})
