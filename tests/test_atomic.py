"""``safeguard_core.output.atomic.Outputs``: nothing in place until the commit, then every staged file."""

from __future__ import annotations

from safeguard_core.output.atomic import Outputs


def test_outputs_stage_nothing_in_place_until_commit(tmp_path):
    out = Outputs(tmp_path)
    out.add("a.json", "{}")
    out.add("b.txt", b"bytes")
    assert not (tmp_path / "a.json").exists() and not (tmp_path / "b.txt").exists()
    assert out.commit() == ["a.json", "b.txt"]
    assert (tmp_path / "a.json").read_text() == "{}" and (tmp_path / "b.txt").read_bytes() == b"bytes"
    assert out.commit() == []  # committed files are not staged again
