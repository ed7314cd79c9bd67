"""Finished (policy, density) cells of an evaluation, kept in ``OUT/cells/`` as each completes.

A cell file holds the trials of one policy at one density, the protocol they ran under and what
identifies the policy (its checkpoint's SHA-256). :func:`semloco.benchmark.runner.evaluate` with
``out`` writes each cell as soon as it is done and, run again with the same ``out``, reads the cells
already there instead of running them: an evaluation killed half-way loses at most the cell in
progress. :func:`check_cells` refuses a folder whose cells ran under another protocol or another
policy of the same name, before any trial.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

import torch

from semloco.benchmark.metrics import TrialRecords
from semloco.benchmark.policies import EvalPolicy
from semloco.benchmark.protocol import Protocol, density_key

CELLS_DIR = "cells"
CELL_FORMAT = 1
_IGNORED = ("densities",)
"""Protocol fields a cell does not depend on (each cell is one density)."""


def cell_protocol(protocol: Protocol, seed: int) -> dict:
    """What a cell's trials depend on: the protocol less its density list, and the env seed."""
    fields = {k: v for k, v in asdict(protocol).items() if k not in _IGNORED}
    return json.loads(json.dumps({**fields, "seed": seed}))


def fingerprint(policy: EvalPolicy) -> dict:
    """The policy's source and a SHA-256: of the file for a checkpoint; for a built-in policy, of
    what it does (its ``signature()``: class, version, gait and options, with the gait and planner
    settings of its task), so that a built-in walk whose settings or version changed does not
    reuse the cells of the old one (a code change must bump ``signature_version``)."""
    digest = None
    if policy.source == "builtin":
        signature = getattr(policy.module, "signature", None)
        text = "\n".join([signature() if callable(signature) else type(policy.module).__name__,
                          repr(policy.task.gait), repr(policy.task.planner)])
        digest = hashlib.sha256(text.encode()).hexdigest()
    elif Path(policy.source).is_file():
        digest = hashlib.sha256(Path(policy.source).read_bytes()).hexdigest()
    return {"source": policy.source, "sha256": digest}


def cell_path(out: Path, policy_name: str, density: float) -> Path:
    from semloco.benchmark.runner import slug

    return Path(out) / CELLS_DIR / f"{slug(policy_name)}_rho{density_key(density)}.json"


def write_cell(out: Path, policy: EvalPolicy, density: float, protocol: Protocol, seed: int, num_envs: int,
               records: TrialRecords) -> Path:
    """Write one finished cell atomically."""
    path = cell_path(out, policy.name, density)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": CELL_FORMAT, "policy": policy.name, **fingerprint(policy), "density": float(density),
               "protocol": cell_protocol(protocol, seed), "num_envs": num_envs, "trials": records.as_dict()}
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload))
    os.replace(tmp, path)
    return path


def read_cell(path: Path) -> tuple[dict, TrialRecords]:
    """``(metadata, records)`` of a cell file."""
    payload = json.loads(Path(path).read_text())
    empty = TrialRecords.empty(0)
    columns = {name: torch.tensor(values, dtype=getattr(empty, name).dtype)
               for name, values in payload.pop("trials").items()}
    return payload, TrialRecords(**columns)


def check_cells(out: Path, protocol: Protocol, policies: list[EvalPolicy], seed: int) -> dict[tuple[str, str], Path]:
    """The finished cells in ``out`` this evaluation can reuse, ``{(policy, density_key): path}``.

    Raises ``ValueError`` naming ``--out`` when the folder holds an evaluation under another
    protocol (naming the fields), a cell of one of ``policies``' names from another checkpoint, or
    an unreadable cell. Cells of a built-in policy that then acted otherwise (another
    :func:`fingerprint`) are not reused: they run again and are overwritten.
    """
    out = Path(out)
    want = cell_protocol(protocol, seed)
    previous = out / "protocol.json"
    if previous.is_file():
        try:
            recorded = json.loads(previous.read_text())
        except ValueError:
            raise ValueError(f"--out: {str(previous)!r} is not readable JSON; choose another --out") from None
        recorded = {**{k: v for k, v in recorded.items() if k not in _IGNORED and k != "versions"},
                    "seed": recorded.get("seed", want["seed"])}
        _refuse_other_protocol(out, recorded, want)
    found = {}
    by_name = {p.name: p for p in policies}
    cells = sorted((out / CELLS_DIR).glob("*.json")) if (out / CELLS_DIR).is_dir() else []
    prints = {}
    for path in cells:
        try:
            meta, _ = read_cell(path)
        except (ValueError, KeyError, TypeError):
            raise ValueError(f"--out: {str(path)!r} is not a readable cell; delete it to run it again") from None
        _refuse_other_protocol(out, meta["protocol"], want)
        policy = by_name.get(meta["policy"])
        if policy is None:
            continue
        if policy.name not in prints:
            prints[policy.name] = fingerprint(policy)
        mine = prints[policy.name]
        same = mine["sha256"] == meta["sha256"] if mine["sha256"] or meta["sha256"] else mine["source"] == meta["source"]
        if not same and policy.source == "builtin" and meta["source"] == "builtin":
            continue  # an older version of the built-in walk: run its cell again
        if not same:
            raise ValueError(f"--out: {str(out)!r} holds results of another policy named {policy.name!r} "
                             f"({meta['source']}); name this one differently (NAME=PATH) or choose another --out")
        found[(policy.name, density_key(meta["density"]))] = path
    return found


def _refuse_other_protocol(out: Path, recorded: dict, want: dict) -> None:
    diff = sorted(k for k in set(recorded) | set(want) if recorded.get(k) != want.get(k))
    if diff:
        raise ValueError(f"--out: {str(out)!r} holds an evaluation under another protocol (fields differ: "
                         f"{', '.join(diff)}); rerun with the same settings to continue it, or choose another --out")
