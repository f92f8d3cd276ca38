"""Policy checkpoints: weights only, with the mission and configuration they belong to.

A checkpoint is two files side by side: ``NAME.pt`` holds nothing but tensors (loaded with
``torch.load(weights_only=True)``, so a checkpoint from a stranger cannot run code) and
``NAME.json`` holds the method, the training configuration, the mission the policy was
trained on and the SHA-256 of the ``.pt`` file. Both are written atomically (temporary file,
then rename), the weights first, so a crash never leaves a half-written checkpoint that
loads. Loading refuses, with one line, a corrupt file, a pair that does not belong together,
and a mission whose physics or task differ from the training mission's.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from policies.errors import CheckpointError
from policies.hdwdrl import Config, HdwdrlAgent
from policies.observation import local_state_dim
from sim_bridge.mission import Mission, mission_from_dict, mission_to_dict

FORMAT = 1
#: Mission sections that change what a policy sees or what it is asked to do.
POLICY_SECTIONS = ("area", "uav", "slot", "users", "channel", "task")
SHIPPED_DIR = Path(__file__).resolve().parent / "checkpoints"


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)  # mkstemp's 0600 would hide a shipped checkpoint from other users
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def paths(path: str | Path) -> tuple[Path, Path]:
    """(weights, metadata) for a checkpoint named by either file or by its stem."""
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in (".pt", ".json") else p
    return stem.with_suffix(".pt"), stem.with_suffix(".json")


def save(path: str | Path, agent: HdwdrlAgent, mission: Mission, extra: dict[str, Any] | None = None) -> Path:
    """Write ``NAME.pt`` and ``NAME.json``; returns the ``.pt`` path."""
    pt, meta = paths(path)
    buf = io.BytesIO()
    torch.save({k: v.detach().clone() for k, v in agent.state_dict().items()}, buf)
    blob = buf.getvalue()
    info = {
        "format": FORMAT,
        "method": agent.cfg.method,
        "config": dataclasses.asdict(agent.cfg),
        "mission": mission_to_dict(mission),
        "n_agents": agent.n_agents,
        "obs_dim": agent.obs_dim,
        "weights_sha256": hashlib.sha256(blob).hexdigest(),
        **(extra or {}),
    }
    _atomic_write(pt, blob)
    _atomic_write(meta, (json.dumps(info, indent=2) + "\n").encode())
    return pt


def _differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        name = f"{prefix}{key}"
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _differences(va, vb, f"{name}.")
        elif va != vb:
            out.append(f"{name} ({va} in training, {vb} here)")
    return out


def load(path: str | Path, mission: Mission | None = None) -> tuple[HdwdrlAgent, dict[str, Any]]:
    """Load a checkpoint; with ``mission``, refuse it unless it was trained for that mission."""
    pt, meta = paths(path)
    try:
        info = json.loads(meta.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{meta}: checkpoint metadata not found (expected beside {pt.name})") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{meta}: unreadable checkpoint metadata ({exc.__class__.__name__})") from None
    if not isinstance(info, dict) or info.get("format") != FORMAT:
        raise CheckpointError(f"{meta}: not a checkpoint of format {FORMAT}")
    try:
        blob = pt.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"{pt}: cannot read weights ({exc.strerror or exc})") from None
    if hashlib.sha256(blob).hexdigest() != info.get("weights_sha256"):
        raise CheckpointError(f"{pt}: weights do not match {meta.name} (corrupt or from another run)")
    try:
        trained_on = mission_from_dict(info["mission"], source=str(meta))
        cfg = Config(**info["config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{meta}: invalid checkpoint metadata ({str(exc).splitlines()[0]})") from None
    if mission is not None:
        here, there = mission_to_dict(mission), mission_to_dict(trained_on)
        diff = _differences({k: there[k] for k in POLICY_SECTIONS}, {k: here[k] for k in POLICY_SECTIONS})
        if diff:
            more = f" and {len(diff) - 3} more" if len(diff) > 3 else ""
            raise CheckpointError(
                f"{pt}: trained on mission '{trained_on.mission.name}', which differs from "
                f"'{mission.mission.name}' in {', '.join(diff[:3])}{more}"
            )
    agent = HdwdrlAgent(cfg, trained_on.uav.count, local_state_dim(trained_on))
    try:
        state = torch.load(io.BytesIO(blob), weights_only=True, map_location="cpu")
        agent.load_state_dict(state)
    except Exception as exc:  # torch raises many kinds for a bad file; all mean the same here
        raise CheckpointError(f"{pt}: unusable weights ({str(exc).splitlines()[0][:120]})") from None
    agent.eval()
    return agent, info


def shipped(mission: Mission, method: str = "hdwdrl") -> Path:
    """The checkpoint shipped with the project for a mission, e.g. paper-default-hdwdrl.pt."""
    return SHIPPED_DIR / f"{mission.mission.name}-{method}.pt"
