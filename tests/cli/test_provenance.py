"""nlimb.provenance: the code a measurement ran."""

from nlimb import provenance


def test_code_digest_changes_with_the_code_only(tmp_path):
    """Chunks count as the same code when the files the runs execute are the same, whatever
    else a commit changed; the device's package links and caches do not count."""
    for top in provenance.CODE_DIRS:
        (tmp_path / top).mkdir()
        (tmp_path / top / "__init__.py").write_text(f"# {top}\n")
    first = provenance.code_digest(tmp_path)
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "RESULTS.md").write_text("results")
    (tmp_path / "learn" / "__pycache__").mkdir()
    (tmp_path / "learn" / "__pycache__" / "x.pyc").write_bytes(b"cache")
    (tmp_path / "nlimb" / "learn").symlink_to("../learn")
    assert provenance.code_digest(tmp_path) == first
    (tmp_path / "learn" / "ppo.py").write_text("lr = 3e-4\n")
    second = provenance.code_digest(tmp_path)
    (tmp_path / "learn" / "ppo.py").write_text("lr = 1e-3\n")
    assert len({first, second, provenance.code_digest(tmp_path)}) == 3
