"""Importing the core first refreshes numba's caches when any jitted source changed (estimator.kernelcache),
so tests that import a kernel module directly never run a stale cached kernel."""
import estimator.core  # noqa: F401
