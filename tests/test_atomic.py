"""``safeguard_core.atomic.Outputs``: the staged names before a commit, nothing in place until it."""

from __future__ import annotations

from safeguard_core.atomic import Outputs


def test_outputs_names_lists_the_staged_files_until_commit(tmp_path):
    out = Outputs(tmp_path)
    assert out.names == []
    out.add("a.json", "{}")
    out.add("b.txt", b"bytes")
    assert out.names == ["a.json", "b.txt"]
    assert not (tmp_path / "a.json").exists() and not (tmp_path / "b.txt").exists()
    assert out.commit() == ["a.json", "b.txt"]
    assert out.names == []
    assert (tmp_path / "a.json").read_text() == "{}" and (tmp_path / "b.txt").read_bytes() == b"bytes"
