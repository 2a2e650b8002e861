"""Site certificates and zenoh configs for the TLS/ACL tests (loopback only).

The site's certificates come from deploy/tls/make-certs.sh (the real admin tool); the rogue
CA and its leaf, which the refusal tests need, are made here only: they never ship in
deploy/.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import zenoh

REPO = Path(__file__).resolve().parents[2]
MAKE_CERTS = REPO / "deploy" / "tls" / "make-certs.sh"
ZENOH_DIR = REPO / "deploy" / "zenoh"
HAVE_OPENSSL = shutil.which("openssl") is not None


def make_certs(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", str(MAKE_CERTS), *map(str, args)],
        check=True,
        capture_output=True,
        text=True,
        timeout=60,
    )


def make_site(
    site: Path,
    cells: Iterable[str] = ("tls",),
    clients: Iterable[str] = ("fleet-manager", "observer"),
    router: bool = False,
) -> Path:
    """A site CA and one bundle per cell (SITE/cell-<id>/), client and the router."""
    make_certs("ca", site)
    for cell_id in cells:
        make_certs("cell", site, cell_id, "localhost")
    for name in clients:
        make_certs("client", site, name)
    if router:
        make_certs("router", site, "localhost")
    return site


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=cwd, timeout=60)


def make_rogue(out: Path, cn: str = "fleet-manager") -> Path:
    """A CA that is not the site's and a leaf it signed with a site CN (by default the
    fleet's): OUT/rogue-ca.pem, OUT/<cn>.pem, OUT/<cn>-key.pem."""
    out.mkdir(parents=True, exist_ok=True)
    _openssl(
        "ecparam", "-name", "prime256v1", "-genkey", "-noout", "-out", "rogue-ca-key.pem", cwd=out
    )
    _openssl(
        "req", "-x509", "-new", "-key", "rogue-ca-key.pem", "-sha256", "-days", "30",
        "-subj", "/CN=rebar-site-ca",
        "-addext", "basicConstraints=critical,CA:TRUE",
        "-addext", "keyUsage=critical,keyCertSign,cRLSign",
        "-out", "rogue-ca.pem", cwd=out,
    )  # fmt: skip
    _openssl(
        "ecparam", "-name", "prime256v1", "-genkey", "-noout", "-out", f"{cn}-key.pem", cwd=out
    )
    _openssl(
        "req", "-new", "-key", f"{cn}-key.pem", "-subj", f"/CN={cn}", "-out", "leaf.csr", cwd=out
    )
    (out / "leaf.ext").write_text(
        "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n"
        "extendedKeyUsage=serverAuth,clientAuth\n"
        "subjectAltName=DNS:localhost,IP:127.0.0.1\n"
    )
    _openssl(
        "x509", "-req", "-in", "leaf.csr", "-CA", "rogue-ca.pem", "-CAkey", "rogue-ca-key.pem",
        "-CAcreateserial", "-days", "30", "-sha256", "-extfile", "leaf.ext", "-out", f"{cn}.pem",
        cwd=out,
    )  # fmt: skip
    return out


def deployed_config(name: str, bundle: Path, cell_id: str, dest: Path) -> Path:
    """deploy/zenoh/<name> with the robot's /etc/rebar-cell/tls paths pointed at BUNDLE
    (a `make-certs.sh cell` output dir) and CELL_ID filled in."""
    text = (ZENOH_DIR / name).read_text()
    text = text.replace("/etc/rebar-cell/tls/", f"{bundle}/").replace("CELL_ID", cell_id)
    dest.write_text(text)
    return dest


def router_config(site: Path, dest: Path, acl: bool = True) -> zenoh.Config:
    text = (ZENOH_DIR / "router-tls-acl.json5").read_text()
    dest.write_text(text.replace("/etc/zenoh/tls/", f"{site / 'router'}/"))
    conf = zenoh.Config.from_file(str(dest))
    if not acl:
        conf.insert_json5("access_control/enabled", "false")
    return conf


def client_config(
    bundle: Path,
    name: str,
    connect: list[str],
    *,
    ca: Path | None = None,
    mode: str = "peer",
) -> zenoh.Config:
    """A site client's session: certificate BUNDLE/<name>.pem, trusting CA (default the
    bundle's ca.pem), connecting to CONNECT, listening nowhere."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("listen/endpoints", "[]")
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5(
        "transport/link/tls",
        json.dumps(
            {
                "root_ca_certificate": str(ca or bundle / "ca.pem"),
                "connect_certificate": str(bundle / f"{name}.pem"),
                "connect_private_key": str(bundle / f"{name}-key.pem"),
                "enable_mtls": True,
            }
        ),
    )
    return c


def linked(session: zenoh.Session) -> bool:
    """Whether the session has a link to any peer or router (its TLS handshake passed)."""
    return bool(list(session.info.peers_zid()) or list(session.info.routers_zid()))


def wait_for(pred: Callable[[], bool], timeout_s: float) -> bool:
    """Poll PRED until true or TIMEOUT_S passes (for state held by the service)."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


class Watch:
    """A subscriber callback that records payloads and sets events: `sentinel` when any
    payload contains SENTINEL, `genuine` when one satisfies IS_GENUINE."""

    def __init__(self, sentinel: bytes, is_genuine: Callable[[str, bytes], bool]) -> None:
        self.sentinel_bytes = sentinel
        self.is_genuine = is_genuine
        self.sentinel = threading.Event()
        self.genuine = threading.Event()
        self.seen: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        key, raw = str(sample.key_expr), sample.payload.to_bytes()
        with self._lock:
            self.seen.append((key, raw[:80]))
        if self.sentinel_bytes in raw:
            self.sentinel.set()
        elif self.is_genuine(key, raw):
            self.genuine.set()
