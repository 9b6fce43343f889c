"""Atomic writes: the target appears whole or not at all, and no temp file is left."""

import pytest

from taichi_garment.atomic import atomic_path, atomic_write, atomic_write_text


def test_atomic_path_renames_into_place_and_keeps_the_suffix(tmp_path):
    target = tmp_path / "sub" / "scene.usda"
    with atomic_path(target, keep_suffix=True) as tmp:
        assert tmp.parent == target.parent and tmp.suffix == ".usda" and tmp != target
        tmp.write_text("#usda 1.0\n")
        assert not target.exists()  # nothing visible until the block ends
    assert target.read_text() == "#usda 1.0\n"
    assert [p.name for p in target.parent.iterdir()] == ["scene.usda"]


def test_atomic_path_error_keeps_the_old_file(tmp_path):
    target = tmp_path / "out.png"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="disk full"), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("disk full")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.png"]


def test_atomic_path_with_nothing_written_raises(tmp_path):
    with pytest.raises(OSError, match="nothing was written"), atomic_path(tmp_path / "x.gif"):
        pass
    assert list(tmp_path.iterdir()) == []


def test_atomic_write_temp_name_matches_stale_cleanup(tmp_path):
    seen = []

    def write(f):
        seen.append(f.name)
        f.write(b"data")

    atomic_write(tmp_path / "manifest.json", write)
    # Readers (affordance.data) remove stale ``.*.tmp`` files left by a crash.
    assert seen[0].endswith(".tmp") and "/." in seen[0]
    assert atomic_write_text(tmp_path / "a.txt", "é").read_bytes() == "é".encode()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "manifest.json"]
