"""A results directory: files moved in at commit, the run before's stale files removed, files of
no manifest listed, the manifest (sizes, hashes, config) last, nothing left on abandon."""

import hashlib
import json

from jaxobs.study.output import ResultSet, read_manifest


def _commit(out, files: dict, config=None):
    rs = ResultSet(out)
    for name, text in files.items():
        rs.write_text(name, text)
    return rs.commit(config or {"seeds": {"count": 2}})


def test_commit_replaces_the_set_and_removes_only_what_a_manifest_listed(tmp_path):
    (tmp_path / "states_old.png").write_text("from a run before manifests")
    (tmp_path / "notes.txt").write_text("the user's")
    first = _commit(tmp_path, {"table2.md": "A", "states_mhe-0.001.png": "png"})
    assert first["removed"] == [] and first["not_ours"] == ["states_old.png"]
    second = _commit(tmp_path, {"table2.md": "B"}, {"seeds": {"count": 8}})
    assert second["removed"] == ["states_mhe-0.001.png"]  # the run before's, not written now
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["manifest.json", "notes.txt", "states_old.png", "table2.md"]
    man = read_manifest(tmp_path)
    assert man["complete"] and man["config"] == {"seeds": {"count": 8}}
    assert man["files"] == {"table2.md": {"bytes": 1, "sha256": hashlib.sha256(b"B").hexdigest()}}
    assert json.loads((tmp_path / "manifest.json").read_text()) == man


def test_abandon_and_a_killed_run_leave_the_set_as_it_was(tmp_path):
    _commit(tmp_path, {"table2.md": "A"})
    rs = ResultSet(tmp_path)
    rs.write_text("table2.md", "half")
    rs.abandon()
    killed = ResultSet(tmp_path)  # never committed nor abandoned: its folder stays hidden
    killed.write_text("table1.md", "x")
    assert (tmp_path / "table2.md").read_text() == "A" and not (tmp_path / "table1.md").exists()
    ResultSet(tmp_path).abandon()  # the next run removes the killed run's staging folder
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json", "table2.md"]
