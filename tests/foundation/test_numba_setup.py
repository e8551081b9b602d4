"""Where numba caches its compiled kernels (hierloc.numba_setup)."""

from __future__ import annotations


def test_numba_cache_dir_choice(monkeypatch, tmp_path):
    from hierloc.numba_setup import choose_cache_dir

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    assert choose_cache_dir() == tmp_path / "mine"
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(blocker / "cache"))  # cannot be created: falls back
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert choose_cache_dir() == tmp_path / "xdg" / "hierloc" / "numba"
