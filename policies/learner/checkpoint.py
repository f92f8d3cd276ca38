"""Policy checkpoints: weights only, with the mission and configuration they belong to.

A checkpoint is three files side by side: ``NAME.pt`` holds nothing but tensors (loaded with
``torch.load(weights_only=True)``, so a checkpoint from a stranger cannot run code), ``NAME.npz``
the same weights as plain arrays (``numpy.load(allow_pickle=False)``: the flying policy needs no
torch, policies/learner/policy.py), and ``NAME.json`` the method, the training configuration, the
mission the policy was trained on and the SHA-256 of both weight files. All are written
atomically (temporary file, then rename), the weights first, so a crash never leaves a
half-written checkpoint that loads. Loading refuses, with one line, a corrupt file, files that
do not belong together, and a mission whose physics or task differ from the training mission's.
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

import numpy as np

from policies.learner.config import Config
from policies.learner.errors import CheckpointError
from policies.learner.observation import local_state_dim
from policies.learner.policy import NumpyPolicy
from sim_bridge.world.mission import Mission, mission_from_dict, mission_to_dict

FORMAT = 1
#: ``kind`` of a checkpoint of the mission-agnostic policy (policies/learner/general_policy.py).
GENERAL = "general"
#: Mission sections that change what a policy sees or what it is asked to do.
POLICY_SECTIONS = ("area", "uav", "slot", "users", "channel", "task")
SHIPPED_DIR = Path(__file__).resolve().parents[1] / "checkpoints"


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` whole or not at all (a kill while writing leaves the old file)."""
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
    """(weights, metadata) for a checkpoint named by any of its files or by its stem."""
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in (".pt", ".json", ".npz") else p
    return stem.with_suffix(".pt"), stem.with_suffix(".json")


def save(path: str | Path, agent, mission: Mission, extra: dict[str, Any] | None = None) -> Path:
    """Write ``NAME.pt``, ``NAME.npz`` and ``NAME.json`` for a torch agent; returns the ``.pt`` path."""
    import torch

    pt, meta = paths(path)
    state = {k: v.detach().clone() for k, v in agent.state_dict().items()}
    buf = io.BytesIO()
    torch.save(state, buf)
    blob = buf.getvalue()
    nbuf = io.BytesIO()
    np.savez(nbuf, **{k: v.numpy() for k, v in state.items()})
    nblob = nbuf.getvalue()
    info = {
        "format": FORMAT,
        "method": agent.cfg.method,
        "config": dataclasses.asdict(agent.cfg),
        "mission": mission_to_dict(mission),
        "n_agents": agent.n_agents,
        "obs_dim": agent.obs_dim,
        "weights_sha256": hashlib.sha256(blob).hexdigest(),
        "arrays_sha256": hashlib.sha256(nblob).hexdigest(),
        **(extra or {}),
    }
    atomic_write(pt, blob)
    atomic_write(pt.with_suffix(".npz"), nblob)
    atomic_write(meta, (json.dumps(info, indent=2) + "\n").encode())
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


def _metadata(path: str | Path, mission: Mission | None) -> tuple[Path, Path, dict[str, Any], Mission, Config]:
    """Read and check NAME.json; with ``mission``, refuse a checkpoint trained for another one."""
    pt, meta = paths(path)
    try:
        info = json.loads(meta.read_text())
    except FileNotFoundError:
        if not pt.exists():
            raise CheckpointError(f"{pt}: no such checkpoint") from None
        raise CheckpointError(  # a lone .pt: from elsewhere, or its metadata lost
            f"{pt}: not a usable checkpoint: {meta.name} is missing beside it "
            f"(planner train writes {pt.stem}.pt, {pt.stem}.npz and {pt.stem}.json together)"
        ) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{meta}: unreadable checkpoint metadata ({exc.__class__.__name__})") from None
    if not isinstance(info, dict) or info.get("format") != FORMAT:
        raise CheckpointError(f"{meta}: not a checkpoint of format {FORMAT}")
    if info.get("kind") == GENERAL:
        raise CheckpointError(f"{pt}: the general policy (any mission), not a per-mission one (load_general)")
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
    return pt, meta, info, trained_on, cfg


def _read_checked(path: Path, digest: str | None, meta: Path) -> bytes:
    try:
        blob = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read weights ({exc.strerror or exc})") from None
    if hashlib.sha256(blob).hexdigest() != digest:
        raise CheckpointError(f"{path}: weights do not match {meta.name} (corrupt or from another run)")
    return blob


def load(path: str | Path, mission: Mission | None = None):
    """Load a checkpoint as a torch agent (to train on, or to compare); with ``mission``,
    refuse it unless it was trained for that mission."""
    import torch

    from policies.learner.networks import HdwdrlAgent

    pt, meta, info, trained_on, cfg = _metadata(path, mission)
    blob = _read_checked(pt, info.get("weights_sha256"), meta)
    agent = HdwdrlAgent(cfg, trained_on.uav.count, local_state_dim(trained_on))
    try:
        state = torch.load(io.BytesIO(blob), weights_only=True, map_location="cpu")
        agent.load_state_dict(state)
    except Exception as exc:  # torch raises many kinds for a bad file; all mean the same here
        raise CheckpointError(f"{pt}: unusable weights ({str(exc).splitlines()[0][:120]})") from None
    agent.eval()
    return agent, info


def load_policy(path: str | Path, mission: Mission | None = None) -> tuple[NumpyPolicy, dict[str, Any]]:
    """Load a checkpoint as the numpy policy that flies (no torch import); same checks as
    :func:`load`. A checkpoint without its ``.npz`` (written before it existed) goes through torch."""
    pt, meta, info, trained_on, cfg = _metadata(path, mission)
    npz = pt.with_suffix(".npz")
    if "arrays_sha256" not in info:
        agent, _ = load(path, mission)
        state = {k: v.numpy() for k, v in agent.state_dict().items()}
    else:
        blob = _read_checked(npz, info["arrays_sha256"], meta)
        try:
            with np.load(io.BytesIO(blob), allow_pickle=False) as z:
                state = {k: z[k] for k in z.files}
        except (OSError, ValueError, KeyError) as exc:
            raise CheckpointError(f"{npz}: unusable weights ({str(exc).splitlines()[0][:120]})") from None
    try:
        policy = NumpyPolicy(cfg, trained_on.uav.count, local_state_dim(trained_on), state)
    except KeyError as exc:
        raise CheckpointError(f"{npz}: weights lack {exc.args[0]!r}") from None
    return policy, info


def save_general(path: str | Path, policy, extra: dict[str, Any] | None = None) -> Path:
    """Write ``NAME.pt`` (the networks' and the episode actor's tensors, ``nets.*`` and
    ``actor.*``) and ``NAME.json`` (the observation layout, the networks' sizes, the fusion and
    ``extra``: how it was trained) for a :class:`~policies.learner.general_policy.GeneralPolicy`."""
    import torch

    pt, meta = paths(path)
    state = {f"nets.{k}": v.detach().clone() for k, v in policy.nets.state_dict().items()}
    if policy.actor is not None:
        state |= {f"actor.{k}": v.detach().clone() for k, v in policy.actor.state_dict().items()}
    buf = io.BytesIO()
    torch.save(state, buf)
    blob = buf.getvalue()
    info = {
        "format": FORMAT,
        "kind": GENERAL,
        "method": "hdwdrl",
        "layout": policy.layout,
        "hidden": policy.nets.hidden,
        "tau": policy.nets.tau,
        "actor_hidden": None if policy.actor is None else policy.actor[0].out_features,
        "fusion": dataclasses.asdict(policy.fusion),
        "ranges": policy.ranges,
        "anchor_margin": policy.anchor_margin,
        "weights_sha256": hashlib.sha256(blob).hexdigest(),
        **(extra or {}),
    }
    atomic_write(pt, blob)
    atomic_write(meta, (json.dumps(info, indent=2) + "\n").encode())
    return pt


def load_general(path: str | Path):
    """Load the general policy: a :class:`~policies.learner.general_policy.GeneralPolicy` and its
    metadata. Refused with one line: a file that is not one, corrupt weights, and a checkpoint
    of another observation layout (its version and this one's named)."""
    import torch

    from policies.learner.general_net import GeneralAgentNets, episode_actor
    from policies.learner.general_obs import LAYOUT
    from policies.learner.general_policy import Fusion, GeneralPolicy

    pt, meta = paths(path)
    try:
        info = json.loads(meta.read_text())
    except FileNotFoundError:
        why = f"{meta.name} is missing beside it" if pt.exists() else "no such checkpoint"
        raise CheckpointError(f"{pt}: {why}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{meta}: unreadable checkpoint metadata ({exc.__class__.__name__})") from None
    if not isinstance(info, dict) or info.get("format") != FORMAT or info.get("kind") != GENERAL:
        raise CheckpointError(f"{pt}: not a general policy (a per-mission checkpoint flies only its own mission)")
    if info.get("layout") != LAYOUT:
        raise CheckpointError(
            f"{pt}: observation layout {info.get('layout')!r}, but this version reads {LAYOUT!r}: retrain it"
        )
    blob = _read_checked(pt, info.get("weights_sha256"), meta)
    try:
        nets = GeneralAgentNets(hidden=int(info["hidden"]), tau=float(info["tau"]))
        actor = None if info.get("actor_hidden") is None else episode_actor(int(info["actor_hidden"]))
        fusion = Fusion(**info["fusion"])
        state = torch.load(io.BytesIO(blob), weights_only=True, map_location="cpu")
        nets.load_state_dict({k[5:]: v for k, v in state.items() if k.startswith("nets.")})
        if actor is not None:
            actor.load_state_dict({k[6:]: v for k, v in state.items() if k.startswith("actor.")})
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{meta}: invalid general checkpoint ({str(exc).splitlines()[0][:120]})") from None
    except Exception as exc:  # torch raises many kinds for a bad file; all mean the same here
        raise CheckpointError(f"{pt}: unusable weights ({str(exc).splitlines()[0][:120]})") from None
    nets.eval()
    margin = info.get("anchor_margin")
    if margin is not None and not (isinstance(margin, (int, float)) and 0 <= margin < 1e3):
        raise CheckpointError(f"{meta}: invalid general checkpoint (anchor_margin {margin!r})")
    return GeneralPolicy(nets, actor, fusion, LAYOUT, info.get("ranges"), margin), info


def is_general(path: str | Path) -> bool:
    """Whether the checkpoint at ``path`` is a general policy (its metadata says so)."""
    try:
        info = json.loads(paths(path)[1].read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(info, dict) and info.get("kind") == GENERAL


def shipped_general() -> Path:
    """The general policy shipped with the project (policies/checkpoints/general.pt)."""
    return SHIPPED_DIR / "general.pt"


def shipped(mission: Mission, method: str = "hdwdrl") -> Path:
    """The checkpoint shipped with the project for a mission, e.g. paper-default-hdwdrl.pt."""
    return SHIPPED_DIR / f"{mission.mission.name}-{method}.pt"
