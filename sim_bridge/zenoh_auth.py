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


def _acl(prefix: str) -> dict:
    """Default deny; the simulator and the planner may do anything on the mission's keys; an
    observer may subscribe to them and receive what is published, nothing else."""
    keys = [f"{prefix}/**"]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {"id": "crew", "messages": _ALL, "flows": ["ingress", "egress"], "permission": "allow", "key_exprs": keys},
            {"id": "read", "messages": _READ, "flows": ["ingress"], "permission": "allow", "key_exprs": keys},
            {"id": "deliver", "messages": _DELIVER, "flows": ["egress"], "permission": "allow", "key_exprs": keys},
        ],
        "subjects": [{"id": "crew", "usernames": ["sim", "planner"]}, {"id": "observers", "usernames": ["observer"]}],
        "policies": [
            {"rules": ["crew"], "subjects": ["crew"]},
            {"rules": ["read", "deliver"], "subjects": ["observers"]},
        ],
    }


def write_local_auth(folder: str | Path, endpoint: str, mission: str, prefix: str = "hdw") -> dict[str, Path]:
    """Generate credentials and one config per role in ``folder``; returns {role: config path}.

    The password file is kept once written (the same credentials for every process of the
    mission); the configs are rewritten each time, so a new endpoint takes effect.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    dictionary = folder / "passwords.txt"
    if not dictionary.exists():
        fd = os.open(dictionary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.writelines(f"{role}:{secrets.token_urlsafe(24)}\n" for role in ROLES)
    passwords = dict(line.strip().split(":", 1) for line in dictionary.read_text().splitlines() if ":" in line)
    out = {}
    for role in ROLES:
        path = folder / f"{role}.json5"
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
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump(cfg, f, indent=2)
        out[role] = path
    return out
