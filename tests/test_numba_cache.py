"""numba's on-disk cache is one folder per state of the package's sources
(caosweep._numba_cache_per_source): a kernel inlining another file's kernel can never run
stale machine code after that file changes."""

import os
import subprocess
import sys

import caosweep

PROBE = ("import os, sys{pre}; import caosweep, numba; "
         "print(os.environ.get('NUMBA_CACHE_DIR')); print(numba.config.CACHE_DIR)")


def _probe(env_dir, numba_first=False):
    # a fresh interpreter: numba reads NUMBA_CACHE_DIR once, at its import
    env = dict(os.environ)
    env.pop("NUMBA_CACHE_DIR", None)
    if env_dir is not None:
        env["NUMBA_CACHE_DIR"] = str(env_dir)
    code = PROBE.format(pre="; import numba" if numba_first else "")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, check=True).stdout.split("\n")
    return out[0], out[1]


def test_cache_folder_is_named_by_the_source_digest(tmp_path):
    digest = caosweep.source_digest()
    assert len(digest) == 16 and int(digest, 16) >= 0
    var, used = _probe(tmp_path)
    assert var == used == str(tmp_path / digest)
    # a child process (a loky worker) inherits the variable: no second level
    var2, used2 = _probe(tmp_path / digest)
    assert var2 == used2 == str(tmp_path / digest)


def test_default_base_and_numba_imported_first(tmp_path):
    digest = caosweep.source_digest()
    var, used = _probe(None)
    assert var == used
    assert var.endswith(os.path.join(".cache", "caosweep", "numba", digest))
    # numba already configured: left alone (documented), never half-changed
    var, used = _probe(tmp_path, numba_first=True)
    assert var == str(tmp_path) and used == str(tmp_path)


def test_digest_follows_every_source_file(tmp_path, monkeypatch):
    import shutil
    from pathlib import Path

    root = Path(caosweep.__file__).parent
    copy = tmp_path / "caosweep"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns("__pycache__", "data"))
    monkeypatch.setattr(caosweep, "__file__", str(copy / "__init__.py"))
    before = caosweep.source_digest()
    assert before == caosweep.source_digest()
    lanes = copy / "optics" / "lanes.py"
    lanes.write_text(lanes.read_text() + "\n# a change in a callee's file\n")
    assert caosweep.source_digest() != before
