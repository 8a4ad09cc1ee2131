"""Why a stage re-runs: its recorded parameters and identity against the spec's, key by key.

A manifest records the job-file sections that are the stage's parameters (`params`), what identifies its
inputs beyond them (`identity`: the input's fingerprint for decode, the weights' SHA-256 and the device for
stream) and the stage's version. The differences come out as dotted keys with old and new values:
`fuse.voxel_fraction 0.00390625 -> 0.0078125`, `resolved.fingerprint.size 1024 -> 2048` (the input file),
`resolved.checkpoint_sha256 ...` (the weights), `version 1 -> 2`.
"""

from __future__ import annotations

from typing import Any

MISSING = "<unset>"


def flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            out.update(flatten(value, name + "."))
        else:
            out[name] = value
    return out


def table_changes(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[tuple[str, Any, Any]]:
    """[(dotted key, old, new)] for every key whose value differs, sorted; a key on one side only has
    MISSING on the other."""
    a, b = flatten(old, prefix), flatten(new, prefix)
    return [(key, a.get(key, MISSING), b.get(key, MISSING)) for key in sorted(set(a) | set(b))
            if a.get(key, MISSING) != b.get(key, MISSING)]


def stage_changes(manifest: dict[str, Any], params: dict[str, Any], identity: dict[str, Any],
                  version: int) -> list[tuple[str, Any, Any]]:
    """What differs between a stage's manifest and what the spec asks of it now."""
    changes = []
    if manifest.get("version") != version:
        changes.append(("version", manifest.get("version"), version))
    changes += table_changes(manifest.get("params") or {}, params)
    if "identity" in manifest:          # manifests from before identities were recorded have none
        seen = {(old, new) for _, old, new in changes}
        changes += [c for c in table_changes(manifest["identity"] or {}, identity, "resolved.")
                    if (c[1], c[2]) not in seen]          # input.path is in the params already
    return changes
