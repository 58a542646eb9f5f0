"""numba's cache tracks only a function's own file: a digest of every jitted source flushes stale caches."""
from pathlib import Path

from numba import njit

from estimator import kernelcache


@njit(cache=True)
def _tiny(x):
    return x + 1.0


def test_a_changed_digest_flushes_and_restamps():
    _tiny(1.0)
    stamp = Path(_tiny._cache._cache_path) / "test-refresh.sha256"
    stamp.unlink(missing_ok=True)
    assert kernelcache.refresh_stale_caches([_tiny], stamp.name) is True
    assert stamp.read_text().strip() == kernelcache.sources_digest()
    assert kernelcache.refresh_stale_caches([_tiny], stamp.name) is False
    stamp.write_text("digest of older sources\n")
    assert kernelcache.refresh_stale_caches([_tiny], stamp.name) is True
    stamp.unlink()


def test_a_function_without_a_cache_is_left_alone():
    @njit(cache=False)
    def uncached(x):
        return x

    assert kernelcache.refresh_stale_caches([uncached], "never-written.sha256") is False


def test_every_jitted_estimator_module_is_covered():
    import estimator.core  # noqa: F401  (imports the codec and every kernel)

    modules = {d.py_func.__module__ for d in kernelcache.loaded_dispatchers()}
    for name in ("estimator.core", "estimator.codec", "estimator.kernels.step", "estimator.kernels.robust",
                 "estimator.kernels.dd1", "estimator.kernels.rls"):
        assert name in modules, name
