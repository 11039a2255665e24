"""The numba-compiled training step's on-disk cache cannot be used to run foreign code.

numba's cache index is a pickle: loading it can run code. Each test puts something where
pourfeel would look for its cache, in one of the ways someone else could: a symlink, a file
owned by another user, a file or folder others can write, a malicious index. The cache must then
not be used (the step is compiled in memory, with one warning) and the planted code never runs.
"""

import os
import pickle
import stat
import warnings
from pathlib import Path

import numpy as np
import pytest
from numba.core import config as numba_config

from pourfeel.estimators import cachedir, jit
from pourfeel.estimators.features import synthetic_trials
from pourfeel.estimators.networks import arch_for
from pourfeel.estimators.training import KernelCacheWarning, TrainConfig, train_estimator

FOREIGN_UID = 54321
ARCH = arch_for("proprioceptive")
KEY = (False, ARCH.electrodes, ARCH.encoder_dim, ARCH.n_direct, ARCH.hidden)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """A fresh cache root under tmp_path and a fresh in-process kernel table."""
    root = tmp_path / "cache"
    monkeypatch.setenv("POURFEEL_CACHE_DIR", str(root))
    monkeypatch.setattr(jit, "_kernels", {})
    monkeypatch.setattr(jit, "_warmup", {})
    monkeypatch.setattr(jit, "_notes", {})
    monkeypatch.setattr(jit, "_warned", set())
    return root


def _chown_foreign(path, monkeypatch):
    """Make ``path`` look owned by another user: chown as root, else pretend to be someone else."""
    if os.geteuid() == 0:
        os.chown(path, FOREIGN_UID, FOREIGN_UID, follow_symlinks=False)
    else:  # pragma: no cover - the CI runs as root; elsewhere every file of ours looks foreign
        monkeypatch.setattr(cachedir, "_uid", lambda: os.geteuid() + 1)


class _Planted:
    """Unpickling this touches ``marker``: what a planted cache index could do."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _plant_index(folder: Path, marker: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    index = folder / "planted.nbi"
    index.write_bytes(pickle.dumps(_Planted(marker)))
    return index


def _refused(*needles):
    """cache_dir() refuses, naming the problem."""
    with pytest.raises(jit.UnsafeCache) as err:
        jit.cache_dir()
    msg = str(err.value)
    assert "\n" not in msg
    for needle in needles:
        assert needle in msg
    return msg


def test_a_fresh_cache_is_private_and_reused_by_the_next_process(cache, tmp_path, monkeypatch):
    elsewhere = tmp_path / "numba-default"
    monkeypatch.setattr(numba_config, "CACHE_DIR", str(elsewhere))  # what NUMBA_CACHE_DIR would say
    fn = jit.step_kernel(KEY)
    assert "cached in" in jit.kernel_note(KEY)
    for d in (cache, cache / "numba"):
        assert stat.S_IMODE(d.stat().st_mode) == 0o700
    files = [p for p in (cache / "numba").rglob("*") if p.is_file()]
    assert any(p.suffix == ".nbi" for p in files) and any(p.suffix == ".nbc" for p in files)
    for p in files:
        st = p.lstat()
        assert st.st_uid == os.geteuid() and not st.st_mode & 0o022
    assert fn.stats.cache_misses and not fn.stats.cache_hits  # compiled and saved
    assert not elsewhere.exists()  # numba's own setting does not move pourfeel's cache
    # a second process (here: an empty kernel table) loads it instead of compiling
    jit.reset()
    again = jit.step_kernel(KEY)
    assert again is not fn and again.stats.cache_hits and not again.stats.cache_misses


def test_an_index_owned_by_someone_else_is_never_loaded(cache, tmp_path, monkeypatch):
    marker = tmp_path / "MARKER"
    jit.cache_dir()
    index = _plant_index(cache / "numba" / "sub", marker)
    _chown_foreign(index, monkeypatch)
    _refused("owned by uid", str(index))
    assert not marker.exists()


def test_an_index_others_can_write_is_refused(cache, tmp_path):
    marker = tmp_path / "MARKER"
    jit.cache_dir()
    index = _plant_index(cache / "numba" / "sub", marker)
    os.chmod(index, 0o666)
    _refused("writable by group or others", str(index))
    assert not marker.exists()


def test_a_folder_inside_the_cache_others_can_write_is_refused(cache):
    jit.cache_dir()
    sub = cache / "numba" / "sub"
    sub.mkdir()
    os.chmod(sub, 0o777)
    _refused("writable by group or others", str(sub))


def test_a_symlink_inside_the_cache_is_refused(cache, tmp_path):
    jit.cache_dir()
    target = _plant_index(tmp_path / "elsewhere", tmp_path / "MARKER")
    (cache / "numba" / "link.nbi").symlink_to(target)
    _refused("symbolic link")


def test_a_fifo_inside_the_cache_is_refused_without_hanging(cache):
    jit.cache_dir()
    os.mkfifo(cache / "numba" / "planted.nbi")  # opening it to read would block
    _refused("neither a folder nor a regular file")


def test_a_symlinked_cache_folder_is_refused(cache, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir(mode=0o700)
    cache.mkdir(mode=0o700)
    (cache / "numba").symlink_to(elsewhere)
    _refused("symbolic link or not a folder")


def test_a_cache_folder_owned_by_someone_else_is_refused(cache, monkeypatch):
    (cache / "numba").mkdir(parents=True, mode=0o700)
    _chown_foreign(cache / "numba", monkeypatch)
    _refused("owned by uid")


def test_an_own_world_writable_folder_is_tightened_before_use(cache):
    (cache / "numba").mkdir(parents=True)
    os.chmod(cache, 0o777)
    os.chmod(cache / "numba", 0o777)
    assert jit.cache_dir() == cache / "numba"
    assert stat.S_IMODE(cache.stat().st_mode) == 0o700
    assert stat.S_IMODE((cache / "numba").stat().st_mode) == 0o700


def test_what_others_planted_in_a_once_open_folder_is_refused_after_tightening(cache, tmp_path, monkeypatch):
    marker = tmp_path / "MARKER"
    (cache / "numba").mkdir(parents=True)
    os.chmod(cache / "numba", 0o777)
    index = _plant_index(cache / "numba", marker)
    _chown_foreign(index, monkeypatch)  # what another user could drop into a 0777 folder
    _refused("owned by uid")
    assert not marker.exists()


def test_a_folder_above_the_cache_that_others_can_write_is_refused(tmp_path, monkeypatch, cache):
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)  # not sticky: anyone could swap the cache folder inside
    root = shared / "pf"
    monkeypatch.setenv("POURFEEL_CACHE_DIR", str(root))
    _refused(f"folder {shared} is writable by group or others")
    assert not root.exists()  # nothing was created under an unsafe folder


def test_a_sticky_world_writable_folder_above_the_cache_is_fine(tmp_path, monkeypatch, cache):
    shared = tmp_path / "sticky"
    shared.mkdir()
    os.chmod(shared, 0o1777)  # like /tmp
    monkeypatch.setenv("POURFEEL_CACHE_DIR", str(shared / "pf"))
    assert jit.cache_dir() == shared / "pf" / "numba"


def test_an_unsafe_cache_is_reported_once_per_problem(cache, tmp_path, monkeypatch):
    jit.cache_dir()
    _chown_foreign(_plant_index(cache / "numba" / "sub", tmp_path / "MARKER"), monkeypatch)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert jit.usable_cache_dir() is None
        assert jit.usable_cache_dir() is None  # another kind, another run: no second warning
    ours = [w for w in seen if issubclass(w.category, KernelCacheWarning)]
    assert len(ours) == 1, [str(w.message) for w in seen]
    assert "\n" not in str(ours[0].message) and "compiled in memory" in str(ours[0].message)
    assert not (tmp_path / "MARKER").exists()


def test_training_on_an_unsafe_cache_compiles_in_memory(cache, tmp_path, monkeypatch):
    marker = tmp_path / "MARKER"
    jit.cache_dir()
    index = _plant_index(cache / "numba" / "sub", marker)
    _chown_foreign(index, monkeypatch)
    trials = synthetic_trials(6, 60, seed=0)
    cfg = TrainConfig(epochs=2, batch_size=100)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        est, hist = train_estimator("proprioceptive", trials, cfg, seed=3)
    assert sum(issubclass(w.category, KernelCacheWarning) for w in seen) == 1
    assert hist.engine == "numba" and "compiled in memory" in jit.kernel_note(KEY)
    assert not marker.exists()
    assert sorted(p.name for p in (cache / "numba").rglob("*")) == ["planted.nbi", "sub"]  # nothing saved there
    # the same mathematics as the torch engine, to float32 rounding
    ref, _ = train_estimator("proprioceptive", trials, TrainConfig(epochs=2, batch_size=100, engine="torch"), seed=3)
    for k in est.weights:
        np.testing.assert_allclose(est.weights[k], ref.weights[k], rtol=0, atol=1e-5)


def test_a_checked_cache_is_walked_once_per_process_until_it_is_no_longer_private(cache, monkeypatch):
    monkeypatch.setattr(jit, "_checked", {})
    first = jit.usable_cache_dir()
    assert first == cache / "numba"
    walks = []
    real = jit._check_contents
    monkeypatch.setattr(jit, "_check_contents", lambda fd, where: (walks.append(where), real(fd, where)))
    assert jit.usable_cache_dir() == first and walks == []  # the simulator's 24 kernels: one walk
    os.chmod(first, 0o777)  # opened to others: checked (and tightened) again before use
    assert jit.usable_cache_dir() == first and walks == [first]
    assert stat.S_IMODE(first.stat().st_mode) == 0o700
