"""Issue 10 / docs/security.md: the TLS path, exercised. A throw-away CA and a server certificate for
localhost (openssl), a Zenoh config with the documented keys, and the whole demo (router with
authentication and access control, plant, monitor) over tls/localhost; a client without the CA cannot
open a session."""
import json
import shutil
import subprocess

import pytest
import zenoh

from propvent.core import net
from tests.conftest import run_propvent

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make test certificates")


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    d = tmp_path_factory.mktemp("tls")

    def ssl(*args):
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)
    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=propvent test CA")
    ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=localhost")
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    ssl("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out",
        "server.pem", "-days", "2", "-extfile", "ext.cnf")
    return d


def tls_config(certs, endpoint) -> str:
    """The user's base config: the documented TLS keys (docs/security.md), scouting off."""
    conf = {"mode": "peer", "listen": {"endpoints": [endpoint]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {"link": {"tls": {"root_ca_certificate": str(certs / "ca.pem"),
                                           "listen_certificate": str(certs / "server.pem"),
                                           "listen_private_key": str(certs / "server.key")}}}}
    path = certs / f"base-{endpoint.rsplit(':', 1)[1]}.json5"
    path.write_text(json.dumps(conf))
    return str(path)


def test_demo_closed_loop_over_tls_with_authentication(certs, tmp_path):
    endpoint = f"tls/localhost:{net.free_port()}"
    r = run_propvent("demo", "--duration", "3", "--listen", endpoint, "--zenoh-config", tls_config(certs, endpoint),
                     "--rerun", str(tmp_path / "tls.rrd"), timeout=240)
    assert "authentication and access control on" in r.stdout
    assert "3000 received, 0 lost" in r.stdout and "0 rejected" in r.stdout


def test_a_client_without_the_ca_cannot_connect(certs):
    endpoint = f"tls/localhost:{net.free_port()}"
    router = net.open_session(tls_config(certs, endpoint), listen=endpoint)
    try:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("connect/timeout_ms", "1500")
        conf.insert_json5("scouting/multicast/enabled", "false")
        with pytest.raises(zenoh.ZError):
            zenoh.open(conf).close()
    finally:
        router.close()
