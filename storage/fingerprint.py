"""Content fingerprints: short stable hashes of files, folders and parameter records.

A fingerprint changes when and only when content changes (not timestamps), so it is safe as a cache key.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from pathlib import Path

_BLOCK = 4 * 2**20


def _new():
    return hashlib.blake2b(digest_size=16)


def fingerprint_paths(paths: Iterable[Path]) -> str:
    """Hash of the bytes of every file under ``paths`` (files or folders), with their relative names.

    Folders are walked in sorted order; names are hashed relative to the folder so that moving a capture
    does not change its fingerprint.
    """
    digest = _new()
    for root in paths:
        root = Path(root)
        files = sorted(p for p in root.rglob("*") if p.is_file()) if root.is_dir() else [root]
        for file in files:
            rel = file.relative_to(root).as_posix() if root.is_dir() else file.name
            digest.update(rel.encode() + b"\0")
            with open(file, "rb") as fh:
                while block := fh.read(_BLOCK):
                    digest.update(block)
            digest.update(b"\1")
    return digest.hexdigest()


def fingerprint_record(record: object) -> str:
    """Hash of a JSON-serialisable record (parameters, upstream fingerprints), independent of key order."""
    text = json.dumps(record, sort_keys=True, separators=(",", ":"), default=str)
    digest = _new()
    digest.update(text.encode())
    return digest.hexdigest()
