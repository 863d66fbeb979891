"""Atomic, durable writes (``emdb_core/atomic.py``): the order of flushes and renames a power cut
needs, and a folder replaced under a reader that polls it."""

from __future__ import annotations

import os
import threading

import numpy as np

from emdb_core import atomic
from emdb_core.atomic import atomic_directory, atomic_savez, exchange


def _record_syscalls(monkeypatch) -> list[tuple[str, str]]:
    """Record each fsync (the path of its descriptor) and each replace (its target)."""
    events: list[tuple[str, str]] = []
    fsync, replace = os.fsync, os.replace

    def recorded_fsync(fd: int) -> None:
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        fsync(fd)

    def recorded_replace(src, dst) -> None:
        events.append(("replace", str(dst)))
        replace(src, dst)

    monkeypatch.setattr(os, "fsync", recorded_fsync)
    monkeypatch.setattr(os, "replace", recorded_replace)
    return events


def test_a_file_is_flushed_renamed_and_its_folder_flushed(tmp_path, monkeypatch):
    events = _record_syscalls(monkeypatch)
    target = tmp_path / "out" / "fit.npz"
    atomic_savez(target, x=np.arange(3))
    assert [e[0] for e in events] == ["fsync", "replace", "fsync"]
    assert events[0][1].startswith(str(target.parent / ".fit.npz.")) and events[1][1] == str(target)
    assert events[2] == ("fsync", str(target.parent))  # the rename itself reaches the disk
    assert np.load(target)["x"].tolist() == [0, 1, 2]


def test_a_folder_is_exchanged_in_one_rename(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    (a / "which").write_text("a")
    (b / "which").write_text("b")
    assert exchange(a, b)  # the file systems this project runs on support it
    assert (a / "which").read_text() == "b" and (b / "which").read_text() == "a"


def test_a_reader_never_sees_a_missing_or_mixed_folder(tmp_path, monkeypatch):
    """A writer replaces a folder of two files 300 times while a reader polls it; every read finds
    the folder, and both files of one version in it (a version already replaced may lose its files
    while it is removed). (With the folder moved aside first and the new one renamed in after, the
    reader found it missing.)"""
    target = tmp_path / "release"
    with atomic_directory(target) as tmp:
        (tmp / "a").write_text("0")
        (tmp / "b").write_text("0")
    monkeypatch.setattr(atomic, "_fsync_tree", lambda root: None)  # the swap is what is tested: fast
    monkeypatch.setattr(atomic, "fsync_folder", lambda path: None)
    done, problems, reads = threading.Event(), [], [0]

    def read(folder: int, name: str) -> bytes:
        fd = os.open(name, os.O_RDONLY, dir_fd=folder)
        try:
            return os.read(fd, 16)
        finally:
            os.close(fd)

    def reader() -> None:  # opens the folder, then both files in the folder it opened
        while not done.is_set():
            try:
                folder = os.open(target, os.O_RDONLY | os.O_DIRECTORY)
            except FileNotFoundError:
                problems.append("missing")
                continue
            try:
                a, b = read(folder, "a"), read(folder, "b")
            except FileNotFoundError as e:  # allowed only in an old version, replaced and being removed
                if os.stat(folder).st_ino == os.stat(target).st_ino:
                    problems.append(f"a file missing from the current folder: {e}")
                continue
            finally:
                os.close(folder)
            if a != b:
                problems.append(f"mixed: {a} / {b}")
            reads[0] += 1

    thread = threading.Thread(target=reader)
    thread.start()
    try:
        for version in range(1, 301):
            with atomic_directory(target) as tmp:
                (tmp / "a").write_text(str(version))
                (tmp / "b").write_text(str(version))
    finally:
        done.set()
        thread.join()
    assert problems == [] and reads[0] > 100
    assert (target / "a").read_text() == "300" and sorted(p.name for p in tmp_path.iterdir()) == ["release"]
