"""Keep numba's on-disk caches coherent with the sources they were compiled from (shell code, not a kernel).

numba's cache checks only the file that defines a function, not the files of the functions it calls or
inlines: a cached ``cycle_step`` would keep running an old ``robust.py``. A digest of every source the jitted
code is built from is stamped beside the cache; a changed digest flushes the caches (a plain recompile, as
after editing the function's own file). Read-only or missing caches are left alone: numba then compiles in
memory or uses what it has.
"""
from __future__ import annotations

import hashlib
import sys
from pathlib import Path

from numba.core.dispatcher import Dispatcher

PACKAGE = Path(__file__).resolve().parent
# every module whose jitted functions are cached, and so every source they can inline
JITTED_MODULES = ("estimator.codec", "estimator.ingest", "estimator.core",
                  *(f"estimator.kernels.{p.stem}" for p in sorted((PACKAGE / "kernels").glob("*.py"))))
STAMP = "estimator-sources.sha256"  # one per cache directory


def sources_digest() -> str:
    """SHA-256 over the names and bytes of the codec, ingest, core and every kernel source file."""
    digest = hashlib.sha256()
    for path in sorted([PACKAGE / "codec.py", PACKAGE / "ingest.py", PACKAGE / "core.py",
                        *(PACKAGE / "kernels").glob("*.py")]):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def refresh_stale_caches(dispatchers, stamp_name: str = STAMP) -> bool:
    """Flush the caches of ``dispatchers`` whose cache directory's stamp is stale; True when any was flushed."""
    by_directory: dict[str, list] = {}
    for dispatcher in dispatchers:
        cache = getattr(dispatcher, "_cache", None)
        directory = getattr(cache, "_cache_path", None)
        if directory is not None:
            by_directory.setdefault(directory, []).append(cache)
    if not by_directory:
        return False
    digest = sources_digest()
    flushed = False
    for directory, caches in by_directory.items():
        stamp = Path(directory) / stamp_name
        try:
            if stamp.is_file() and stamp.read_text().strip() == digest:
                continue
            for cache in caches:
                cache.flush()
            stamp.parent.mkdir(parents=True, exist_ok=True)
            stamp.write_text(digest + "\n")
            flushed = True
        except OSError:
            continue
    return flushed


def loaded_dispatchers() -> list:
    """The jitted functions of the estimator modules imported so far."""
    found = []
    for name in JITTED_MODULES:
        module = sys.modules.get(name)
        if module is not None:
            found.extend(obj for obj in vars(module).values() if isinstance(obj, Dispatcher))
    return found


def refresh_estimator_caches() -> bool:
    """refresh_stale_caches over every loaded estimator kernel (called once core.py is imported)."""
    return refresh_stale_caches(loaded_dispatchers())
