"""Raw folders' fingerprints with the cache: equal to a full hash, hashed again only where a file
changed, even one rewritten with its size and modification time put back."""

from __future__ import annotations

import os

from emdb_core.ingest import fingerprint as fp
from emdb_core.ingest.fingerprint import FingerprintCache, folder_fingerprint


def _capture(root):
    for seq in ("00_a", "01_b"):
        (root / seq / "masks").mkdir(parents=True)
        (root / seq / "em.parquet").write_bytes(os.urandom(5000))
        for i in range(3):
            (root / seq / "masks" / f"{i:06d}.png").write_bytes(os.urandom(100))
    return root


def _hashed_files(monkeypatch) -> list[str]:
    read: list[str] = []
    update = fp._update

    def counting(h, path, chunk=1 << 20):
        read.append(path.name)
        update(h, path, chunk)

    monkeypatch.setattr(fp, "_update", counting)
    return read


def test_the_cache_gives_the_full_hash_and_reads_only_changed_folders(tmp_path, monkeypatch):
    raw = _capture(tmp_path / "raw")
    cache = FingerprintCache(tmp_path / "out" / "cache.sqlite")
    full = {seq: folder_fingerprint(raw / seq) for seq in ("00_a", "01_b")}
    read = _hashed_files(monkeypatch)
    assert {seq: cache.fingerprint(raw / seq) for seq in full} == full and len(read) == 8  # first time: hashed
    read.clear()
    assert {seq: cache.fingerprint(raw / seq) for seq in full} == full and read == []  # unchanged: no byte read
    em = raw / "01_b" / "em.parquet"
    st = em.stat()
    em.write_bytes(os.urandom(5000))  # the same size, and its modification time put back
    os.utime(em, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert em.stat().st_size == st.st_size and em.stat().st_mtime_ns == st.st_mtime_ns
    changed = cache.fingerprint(raw / "01_b")
    assert changed == folder_fingerprint(raw / "01_b") != full["01_b"]
    read.clear()
    assert cache.fingerprint(raw / "00_a") == full["00_a"] and read == []
    (raw / "00_a" / "masks" / "000003.png").write_bytes(b"new")  # a file added
    assert cache.fingerprint(raw / "00_a") == folder_fingerprint(raw / "00_a") != full["00_a"]


def test_a_cache_that_cannot_be_written_is_bypassed(tmp_path):
    raw = _capture(tmp_path / "raw")
    (tmp_path / "blocked").write_text("a file where the cache's folder would be")
    cache = FingerprintCache(tmp_path / "blocked" / "cache.sqlite")
    assert cache.fingerprint(raw / "00_a") == folder_fingerprint(raw / "00_a")


def test_looping_links_are_skipped_and_any_name_is_hashed(tmp_path):
    """A raw folder holding links to themselves, to each other and to a folder above them, and a
    file whose name is not UTF-8 (the file system allows any bytes): the fingerprint skips the
    loops and hashes the odd name by its bytes; the odd file's content counts."""
    root = _capture(tmp_path / "raw")
    plain = folder_fingerprint(root)
    (root / "00_a" / "self").symlink_to("self")
    (root / "00_a" / "x1").symlink_to("x2")
    (root / "00_a" / "x2").symlink_to("x1")
    (root / "00_a" / "up").symlink_to("..")
    assert folder_fingerprint(root) == plain and FingerprintCache(tmp_path / "c.sqlite").fingerprint(root) == plain
    odd = os.fsdecode(b"take\xff.bin")
    (root / "01_b" / odd).write_bytes(b"1")
    first = folder_fingerprint(root)
    (root / "01_b" / odd).write_bytes(b"2")
    assert first != plain and folder_fingerprint(root) not in (plain, first)


def test_a_linked_folder_is_followed_as_the_readers_follow_it(tmp_path):
    """A method's predictions linked in from elsewhere are evaluated through the link, so a change
    there changes the predictions folder's fingerprint, with the cache too."""
    elsewhere = tmp_path / "disk2" / "method_a" / "P0_00_a"
    elsewhere.mkdir(parents=True)
    (elsewhere / "prediction.npz").write_bytes(b"1")
    predictions = tmp_path / "predictions"
    predictions.mkdir()
    (predictions / "method_a").symlink_to(elsewhere.parent)
    cache = FingerprintCache(tmp_path / "c.sqlite")
    first = cache.fingerprint(predictions)
    (tmp_path / "empty").mkdir()
    assert first == folder_fingerprint(predictions) != folder_fingerprint(tmp_path / "empty")
    (elsewhere / "prediction.npz").write_bytes(b"2")
    assert cache.fingerprint(predictions) == folder_fingerprint(predictions) != first
