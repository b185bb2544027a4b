import hashlib

import pytest

from storage import fingerprint
from storage.fingerprint import fingerprint_paths, fingerprint_record


@pytest.fixture
def small_blocks(monkeypatch):
    """Blocks of 8 bytes, so that a few bytes make a file of several blocks."""
    monkeypatch.setattr(fingerprint, "_BLOCK", 8)


def _b2(data: bytes) -> bytes:
    return hashlib.blake2b(data, digest_size=16).digest()


def test_file_fingerprint_is_the_hash_of_its_block_hashes_in_order(tmp_path, small_blocks):
    data = b"0123456789abcdefXYZ"  # blocks of 8, 8 and 3 bytes
    (tmp_path / "scan.r3d").write_bytes(data)
    file_digest = _b2(_b2(data[:8]) + _b2(data[8:16]) + _b2(data[16:]))
    expected = hashlib.blake2b(b"scan.r3d\0" + file_digest + b"\1", digest_size=16).hexdigest()
    assert fingerprint_paths([tmp_path / "scan.r3d"]) == expected


def test_a_one_block_file_follows_the_same_rule(tmp_path, small_blocks):
    (tmp_path / "a").write_bytes(b"12345678")  # exactly one block
    expected = hashlib.blake2b(b"a\0" + _b2(_b2(b"12345678")) + b"\1", digest_size=16).hexdigest()
    assert fingerprint_paths([tmp_path / "a"]) == expected


def test_any_changed_byte_changes_the_fingerprint_and_moving_the_folder_does_not(tmp_path, small_blocks):
    data = bytes(range(40))
    for where in ("one", "two"):
        (tmp_path / where).mkdir()
        (tmp_path / where / "f.bin").write_bytes(data)
    assert fingerprint_paths([tmp_path / "one"]) == fingerprint_paths([tmp_path / "two"])
    reference = fingerprint_paths([tmp_path / "one"])
    for i in (0, 7, 8, 39):
        changed = bytearray(data)
        changed[i] ^= 1
        (tmp_path / "two" / "f.bin").write_bytes(bytes(changed))
        assert fingerprint_paths([tmp_path / "two"]) != reference, i
    (tmp_path / "two" / "f.bin").write_bytes(data + b"\0")  # a longer file
    assert fingerprint_paths([tmp_path / "two"]) != reference


def test_empty_file_and_record_key_order(tmp_path):
    (tmp_path / "empty").write_bytes(b"")
    assert fingerprint_paths([tmp_path / "empty"]) == hashlib.blake2b(b"empty\0" + _b2(_b2(b"")) + b"\1", digest_size=16).hexdigest()
    assert fingerprint_record({"a": 1, "b": [2, 3]}) == fingerprint_record({"b": [2, 3], "a": 1})
