"""Authenticated zenoh for one mission: generated passwords and access control, as config files.

Without this, anyone who can reach a zenoh endpoint of the mission can publish a status, a
telemetry sample or a user report (docs/RELIABILITY.md). :func:`write_local_auth` generates,
in a folder of the operator's, a password dictionary (mode 0600) and one zenoh JSON5 file per
role, to pass as ``--zenoh-config``:

* ``sim.json5``: the simulator (users ``sim``), listening on the mission's endpoint;
* ``planner.json5``: the planner service (user ``planner``), connecting to it;
* ``observer.json5``: a read-only client (user ``observer``), e.g. a dashboard.

Every link goes to the simulator's endpoint, which checks zenoh's user/password on connection
(a peer without a valid pair is refused) and enforces the access control per remote user: the
simulator and the planner may do everything on the mission's keys; an observer may only
subscribe (and receive): a put or a liveliness token from it is dropped at the hub. In zenoh
only the listening side of a link authenticates the other, so the clients do not listen (no
direct link around the hub) and hold only their own password; the dictionary stays with the
simulator. Rules apply to remote peers only: what a process publishes itself is not filtered.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path

ROLES = ("sim", "planner", "observer")
_ALL = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
        "declare_liveliness_subscriber", "liveliness_query"]  # fmt: skip
_READ = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_DELIVER = ["put", "delete", "liveliness_token", "reply"]


#: What each role may publish (puts, deletes, liveliness tokens), below the mission's keys: the
#: simulator (or the vehicles' bridges) the vehicles' telemetry and captures, the users'
#: reports and the world's status; the planner its plans, its status and its planner token.
WRITES = {
    "sim": ("uav/**", "gu/**", "status", "alive/uav/**", "alive/gu/**"),
    "planner": ("plan/**", "status", "alive/planner/**"),
}
_PUBLISH = ["put", "delete", "liveliness_token"]


def _acl(
    prefix: str,
    crew: tuple[str, ...] = ("sim", "planner"),
    observers: tuple[str, ...] = ("observer",),
    by: str = "usernames",
) -> dict:
    """Default deny, on the mission's keys only. Every member of the crew may subscribe to them
    and be told everything; the simulator and the planner may publish only on their own keys
    (:data:`WRITES`: a planner cannot forge telemetry, nor the simulator a plan); any other crew
    member (a router relaying the other site's clients) may do everything; an observer may
    subscribe and receive, nothing else. ``by``: how a link is named, ``usernames``
    (user/password) or ``cert_common_names`` (mutual TLS)."""
    keys = [f"{prefix}/**"]
    rules = [
        {"id": "relay", "messages": _ALL, "flows": ["ingress", "egress"], "permission": "allow", "key_exprs": keys},
        {"id": "told", "messages": _ALL, "flows": ["egress"], "permission": "allow", "key_exprs": keys},
        {"id": "read", "messages": _READ, "flows": ["ingress"], "permission": "allow", "key_exprs": keys},
        {"id": "deliver", "messages": _DELIVER, "flows": ["egress"], "permission": "allow", "key_exprs": keys},
    ]
    subjects, policies = [], []
    for who in crew:
        subjects.append({"id": who, by: [who]})
        if who in WRITES:
            rules.append({"id": f"writes-{who}", "messages": _PUBLISH, "flows": ["ingress"], "permission": "allow",
                          "key_exprs": [f"{prefix}/{k}" for k in WRITES[who]]})  # fmt: skip
            policies.append({"rules": ["told", "read", f"writes-{who}"], "subjects": [who]})
        else:
            policies.append({"rules": ["relay"], "subjects": [who]})
    if observers:
        subjects.append({"id": "observers", by: list(observers)})
        policies.append({"rules": ["read", "deliver"], "subjects": ["observers"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _observers_read_only() -> dict:
    """Router B's access control. In zenoh only the listening side of a link learns the other's
    user name, so router B knows the names of its own clients (every one authenticated) but not
    router A's, on the link it opened itself: a default-deny list would cut that link. So the
    default is allow, and observers may not write: no put, delete, liveliness token, queryable
    or reply from them (subscribing and receiving stay allowed)."""
    writes = ["put", "delete", "liveliness_token", "declare_queryable", "reply"]
    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": [
            {"id": "no-writes", "messages": writes, "flows": ["ingress"], "permission": "deny", "key_exprs": ["**"]}
        ],
        "subjects": [{"id": "observers", "usernames": ["observer"]}],
        "policies": [{"rules": ["no-writes"], "subjects": ["observers"]}],
    }


def _secret(path: Path, data: str | bytes, exclusive: bool = False) -> Path:
    """Write ``data`` to ``path`` readable by its owner only (mode 0600 from creation on);
    ``exclusive``: fail if it exists."""
    flags = os.O_WRONLY | os.O_CREAT | (os.O_EXCL if exclusive else os.O_TRUNC)
    with os.fdopen(os.open(path, flags, 0o600), "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)
    return path


def _passwords(folder: Path, users: tuple[str, ...], name: str = "passwords.txt") -> tuple[Path, dict[str, str]]:
    """The password dictionary in ``folder`` (mode 0600, random per user), created once and kept;
    a user missing from an existing file is an error (delete the file to start again)."""
    dictionary = folder / name
    if not dictionary.exists():
        _secret(dictionary, "".join(f"{user}:{secrets.token_urlsafe(24)}\n" for user in users), exclusive=True)
    passwords = dict(line.strip().split(":", 1) for line in dictionary.read_text().splitlines() if ":" in line)
    if missing := [u for u in users if u not in passwords]:
        raise ValueError(f"{dictionary} has no password for {', '.join(missing)}: delete it to generate a new one")
    return dictionary, passwords


def _write(path: Path, cfg: dict) -> Path:
    return _secret(path, json.dumps(cfg, indent=2))


def _dictionary(folder: Path, name: str, passwords: dict[str, str], users: tuple[str, ...]) -> Path:
    """One router's own dictionary: only the users that connect to it (and the other router)."""
    return _secret(folder / name, "".join(f"{u}:{passwords[u]}\n" for u in users))


SITE_USERS = ("router-a", "router-b", "sim", "planner", "observer")
TLS_HINT = "mutual TLS needs the 'cryptography' package: pip install 'hdwdrl-planner[tls]'"


def _host(endpoint: str) -> str:
    """The host of a ``tls/HOST:PORT`` endpoint (brackets of an IPv6 address removed)."""
    if not endpoint.startswith("tls/"):
        raise ValueError(f"mutual TLS needs tls/ endpoints, got {endpoint!r} (e.g. tls/10.0.0.1:7501)")
    return endpoint[4:].rsplit(":", 1)[0].strip("[]")


def _certificates(folder: Path, names: dict[str, list[str]], days: int = 365) -> dict[str, tuple[Path, Path]]:
    """A mission certificate authority (``ca.pem``; its key ``ca.key``, mode 0600, made once and
    kept) and, per name, a key and a certificate signed by it: common name = the name (what the
    access control matches), subject alternative names = the hosts it listens on (what a
    connecting side verifies). ECDSA P-256. Returns {name: (key, certificate)}."""
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:  # pragma: no cover - depends on the installation
        raise ValueError(TLS_HINT) from None
    import datetime
    import ipaddress

    now = datetime.datetime.now(datetime.UTC)
    pem = serialization.Encoding.PEM

    def key_bytes(key) -> bytes:
        return key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())

    ca_key_path, ca_path = folder / "ca.key", folder / "ca.pem"
    if ca_key_path.exists() and ca_path.exists():
        ca_key = serialization.load_pem_private_key(ca_key_path.read_bytes(), None)
        ca = x509.load_pem_x509_certificate(ca_path.read_bytes())
    else:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"hdwdrl mission CA {secrets.token_hex(4)}")])
        ca = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(ca_key.public_key())
              .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
              .not_valid_after(now + datetime.timedelta(days=days))
              .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
              .sign(ca_key, hashes.SHA256()))  # fmt: skip
        _secret(ca_key_path, key_bytes(ca_key))
        ca_path.write_bytes(ca.public_bytes(pem))
    usage = x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH])
    out = {}
    for who, hosts in names.items():
        key = ec.generate_private_key(ec.SECP256R1())
        sans = []
        for h in hosts:
            try:
                sans.append(x509.IPAddress(ipaddress.ip_address(h)))
            except ValueError:
                sans.append(x509.DNSName(h))
        builder = (x509.CertificateBuilder()
                   .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, who)]))
                   .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
                   .not_valid_before(now - datetime.timedelta(minutes=5))
                   .not_valid_after(now + datetime.timedelta(days=days))
                   .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                   .add_extension(usage, critical=False))  # fmt: skip
        if sans:
            builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
        cert = builder.sign(ca_key, hashes.SHA256())
        (folder / f"{who}.pem").write_bytes(cert.public_bytes(pem))
        out[who] = (_secret(folder / f"{who}.key", key_bytes(key)), folder / f"{who}.pem")
    return out


def _tls(certs: dict[str, tuple[Path, Path]], ca: Path, who: str, listens: bool) -> dict:
    """The zenoh TLS block of ``who``: its key and certificate for the links it opens (and the
    ones it accepts, if it listens), the mission CA to verify the other side, mTLS on."""
    key, cert = (str(p.resolve()) for p in certs[who])
    tls = {"root_ca_certificate": str(ca.resolve()), "enable_mtls": True, "verify_name_on_connect": True,
           "connect_private_key": key, "connect_certificate": cert}  # fmt: skip
    if listens:
        tls |= {"listen_private_key": key, "listen_certificate": cert}
    return {"transport": {"link": {"tls": tls}}}


def write_sites_auth(
    folder: str | Path, endpoint_a: str, endpoint_b: str, mission: str, prefix: str = "hdw", tls: bool = False
) -> dict[str, Path]:
    """Authenticated configs for the two-site deployment of docs/DEPLOYMENT.md; {name: path}.

    ``router-site-a.json5`` listens on ``endpoint_a`` for the field site's clients (the simulator
    or the vehicles' bridges, user ``sim``) and for router B (user ``router-b``): default deny,
    the crew rules for both on the mission's keys. ``router-site-b.json5`` listens on
    ``endpoint_b`` for the operations site's clients (``planner``; ``observer``: read only, see
    :func:`_observers_read_only`) and connects to router A with its own password. Each site's
    router enforces the access control for its own clients; the routers trust each other.
    ``client-site-a.json5``, ``client-site-b.json5`` and
    ``observer-site-b.json5`` are the clients' files, each with its own password only. Each
    router gets a dictionary of the users that connect to it (``passwords-site-a.txt``,
    ``passwords-site-b.txt``, mode 0600), to copy to that site's host with its config; the
    generated ``passwords.txt`` is the master copy.

    With ``tls`` (``tls/`` endpoints), mutual TLS replaces the passwords: a mission CA and one
    certificate per user (:func:`_certificates`), every link encrypted and both of its ends
    named by their certificates, so router B, too, can deny by default (crew ``planner`` and
    ``router-a``, observers read only). Copy to each host its config, its ``.key`` and ``.pem``
    and ``ca.pem``; ``ca.key`` stays with whoever issues certificates.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if tls:
        return _write_sites_tls(folder, endpoint_a, endpoint_b, f"{prefix}/{mission}")
    _, pw = _passwords(folder, SITE_USERS)
    keys = f"{prefix}/{mission}"
    dict_a = _dictionary(folder, "passwords-site-a.txt", pw, ("sim", "router-b", "router-a"))
    dict_b = _dictionary(folder, "passwords-site-b.txt", pw, ("planner", "observer", "router-a", "router-b"))
    base = {"scouting": {"multicast": {"enabled": False}}}

    def auth(user: str, dictionary: Path | None = None) -> dict:
        usrpwd = {"user": user, "password": pw[user]}
        if dictionary is not None:
            usrpwd["dictionary_file"] = str(dictionary.resolve())
        return {"transport": {"auth": {"usrpwd": usrpwd}}}

    files = {
        "router-site-a": base | {"mode": "router", "listen": {"endpoints": [endpoint_a]},
                                 "access_control": _acl(keys, crew=("sim", "router-b"), observers=())}
        | auth("router-a", dict_a),
        "router-site-b": base | {"mode": "router", "listen": {"endpoints": [endpoint_b]},
                                 "connect": {"endpoints": [endpoint_a]}, "access_control": _observers_read_only()}
        | auth("router-b", dict_b),
        "client-site-a": base | {"mode": "client", "connect": {"endpoints": [endpoint_a]}} | auth("sim"),
        "client-site-b": base | {"mode": "client", "connect": {"endpoints": [endpoint_b]}} | auth("planner"),
        "observer-site-b": base | {"mode": "client", "connect": {"endpoints": [endpoint_b]}} | auth("observer"),
    }  # fmt: skip
    return {name: _write(folder / f"{name}.json5", cfg) for name, cfg in files.items()}


def _write_sites_tls(folder: Path, endpoint_a: str, endpoint_b: str, keys: str) -> dict[str, Path]:
    host_a, host_b = _host(endpoint_a), _host(endpoint_b)
    certs = _certificates(folder, {"router-a": [host_a], "router-b": [host_b], "sim": [], "planner": [],
                                   "observer": []})  # fmt: skip
    ca = folder / "ca.pem"
    base = {"scouting": {"multicast": {"enabled": False}}}
    cn = "cert_common_names"
    files = {
        "router-site-a": base | {"mode": "router", "listen": {"endpoints": [endpoint_a]},
                                 "access_control": _acl(keys, crew=("sim", "router-b"), observers=(), by=cn)}
        | _tls(certs, ca, "router-a", listens=True),
        "router-site-b": base | {"mode": "router", "listen": {"endpoints": [endpoint_b]},
                                 "connect": {"endpoints": [endpoint_a]},
                                 "access_control": _acl(keys, ("planner", "router-a"), ("observer",), by=cn)}
        | _tls(certs, ca, "router-b", listens=True),
        "client-site-a": base | {"mode": "client", "connect": {"endpoints": [endpoint_a]}}
        | _tls(certs, ca, "sim", listens=False),
        "client-site-b": base | {"mode": "client", "connect": {"endpoints": [endpoint_b]}}
        | _tls(certs, ca, "planner", listens=False),
        "observer-site-b": base | {"mode": "client", "connect": {"endpoints": [endpoint_b]}}
        | _tls(certs, ca, "observer", listens=False),
    }  # fmt: skip
    return {name: _write(folder / f"{name}.json5", cfg) for name, cfg in files.items()}


#: Per publisher and key, at most this many messages a second pass a listener (hub or router):
#: ten times the fastest honest stream (telemetry at PX4's 10 Hz; one status, plan and user
#: report per slot, 8.5 Hz at the demo's 50x).
DEFAULT_MAX_RATE_HZ = 100.0
#: The listeners among the generated files: the hub, and the two sites' routers.
LISTENERS = ("sim", "router-site-a", "router-site-b")


def rate_limits(root: str, uavs: int, users: int, hz: float) -> list[dict]:
    """zenoh downsampling on a listener's ingress, i.e. per link (one publisher: every client
    has its own) and per key: at most ``hz`` puts a second on each key that the mission's peers
    publish as a stream (status, plans, telemetry, the users' reports), whatever else the same
    publisher sends. zenoh keeps the first message of a burst and drops the rest, which suits
    streams whose next sample supersedes the last. Captures are exempt: they are events, and
    none may be lost (the planner's per-key token bucket still bounds them). Keys follow
    :class:`sim_bridge.bus.contract.Keys` with system ids 1..uavs and users 0..users-1."""
    keys = [f"{root}/status"]
    keys += [f"{root}/plan/{s}" for s in range(1, uavs + 1)]
    keys += [f"{root}/uav/{s}/telemetry" for s in range(1, uavs + 1)]
    keys += [f"{root}/gu/{n}/report" for n in range(users)]
    rules = [{"key_expr": k, "freq": float(hz)} for k in keys]
    return [{"id": "per-publisher", "messages": ["put"], "flows": ["ingress"], "rules": rules}]


def add_rate_limits(files: dict[str, Path], root: str, uavs: int, users: int, hz: float) -> None:
    """Write :func:`rate_limits` into the listeners' configs among ``files`` (from
    :func:`write_local_auth` or :func:`write_sites_auth`)."""
    for name in LISTENERS:
        if name in files:
            cfg = json.loads(files[name].read_text())
            cfg["downsampling"] = rate_limits(root, uavs, users, hz)
            _write(files[name], cfg)


def write_local_auth(
    folder: str | Path, endpoint: str, mission: str, prefix: str = "hdw", tls: bool = False
) -> dict[str, Path]:
    """Generate credentials and one config per role in ``folder``; returns {role: config path}.

    The password file is kept once written (the same credentials for every process of the
    mission); the configs are rewritten each time, so a new endpoint takes effect. With ``tls``
    (a ``tls/`` endpoint), mutual TLS instead: the mission CA and one certificate per role
    (:func:`_certificates`), the access control by common name, every link encrypted.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if tls:
        certs = _certificates(folder, {"sim": [_host(endpoint)], "planner": [], "observer": []})
        base = {"mode": "peer", "scouting": {"multicast": {"enabled": False}}}
        hub = {
            "listen": {"endpoints": [endpoint]},
            "access_control": _acl(f"{prefix}/{mission}", by="cert_common_names"),
        }
        client = {"listen": {"endpoints": []}, "connect": {"endpoints": [endpoint]}}
        ca = folder / "ca.pem"
        configs = {r: base | (hub if r == "sim" else client) | _tls(certs, ca, r, r == "sim") for r in ROLES}
        return {role: _write(folder / f"{role}.json5", cfg) for role, cfg in configs.items()}
    dictionary, passwords = _passwords(folder, ROLES)
    out = {}
    for role in ROLES:
        cfg: dict = {"mode": "peer", "scouting": {"multicast": {"enabled": False}}}
        if role == "sim":
            # The hub: it alone verifies passwords (only the listening side of a zenoh link
            # does) and enforces the access control, on every link to it.
            auth = {"user": role, "password": passwords[role], "dictionary_file": str(dictionary.resolve())}
            cfg |= {"listen": {"endpoints": [endpoint]}, "access_control": _acl(f"{prefix}/{mission}")}
        else:
            # A client: its own password only, and no listener, so every message it sends or
            # receives passes the hub's checks (no direct link to it for a peer to open).
            auth = {"user": role, "password": passwords[role]}
            cfg |= {"listen": {"endpoints": []}, "connect": {"endpoints": [endpoint]}}
        cfg["transport"] = {"auth": {"usrpwd": auth}}
        out[role] = _write(folder / f"{role}.json5", cfg)
    return out
