"""Content fingerprints: short stable hashes of files, folders and parameter records.

A fingerprint changes when and only when content changes (not timestamps), so it is safe as a cache key.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from storage.capture import default_workers

_BLOCK = 4 * 2**20


def _new(data: bytes = b""):
    return hashlib.blake2b(data, digest_size=16)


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
            digest.update(_file_digest(file))
            digest.update(b"\1")
    return digest.hexdigest()


def _file_digest(file: Path) -> bytes:
    """Hash of a file's bytes: of the hashes of its blocks of ``_BLOCK`` bytes, in order, each block read and
    hashed by a thread of one per core (reading and hashing release the GIL; a 560 MB capture took 1.07 s on
    one core, and every run hashes its capture). Blocks are read, not mapped: a mapped file's pages would
    count in the process's resident memory."""
    size = file.stat().st_size
    digest = _new()
    if size <= _BLOCK:
        digest.update(_new(file.read_bytes()).digest())
        return digest.digest()
    fd = os.open(file, os.O_RDONLY)
    try:
        with ThreadPoolExecutor(default_workers(), thread_name_prefix="fingerprint") as pool:
            for block_digest in pool.map(lambda start: _new(os.pread(fd, _BLOCK, start)).digest(), range(0, size, _BLOCK)):
                digest.update(block_digest)
    finally:
        os.close(fd)
    return digest.digest()


def fingerprint_record(record: object) -> str:
    """Hash of a JSON-serialisable record (parameters, upstream fingerprints), independent of key order."""
    text = json.dumps(record, sort_keys=True, separators=(",", ":"), default=str)
    digest = _new()
    digest.update(text.encode())
    return digest.hexdigest()
