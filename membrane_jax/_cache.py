"""The persistent compilation cache: compiled programs kept between processes.

Most of the time of a first answer is XLA compiling the solver's programs (tens of
seconds each on a small machine); JAX's persistent compilation cache keeps them on
disk, so a second process loads them instead. `setup_cache` (called once, by
`membrane_jax/__init__.py`) switches it on:

- the directory is `$MEMBRANE_JAX_CACHE_DIR` if set (`off` switches the cache off),
  else `$XDG_CACHE_HOME/membrane_jax/<versions>` (`~/.cache/...` without
  `XDG_CACHE_HOME`), one directory per package, JAX and jaxlib version;
- a cache directory the user chose for JAX (`jax_compilation_cache_dir`, by
  `jax.config.update` before the import or `JAX_COMPILATION_CACHE_DIR`) is used as it
  is and never replaced, and `jax_enable_compilation_cache=False` is respected;
- every program is cached, however small or quick to compile
  (`jax_persistent_cache_min_compile_time_secs = 0`,
  `jax_persistent_cache_min_entry_size_bytes = -1`), unless the user set those flags.

A directory that cannot be created or written gives one `CacheWarning` and a run
without the cache (slower, never a failure). Reading a damaged entry is JAX's
business: it warns, compiles the program again and runs normally (tested in
`tests/test_cache.py`); `remove_damaged_entries` deletes such entries
(`membrane-jax warmup` runs it). A program with a host callback (e.g. an
`equinox.error_if` check compiled as a callback, the default of `EQX_ON_ERROR`) is
never written to the cache (JAX's rule: the callback's address is part of it).

The cache skips compilation only; `_programs` keeps the large programs' traced form
(exported StableHLO) in the same directory's `programs/`, which skips tracing too.
"""

from __future__ import annotations

import importlib.metadata
import os
import tempfile
import warnings
import zlib
from collections.abc import Mapping

import jax

ENV_VAR = "MEMBRANE_JAX_CACHE_DIR"
OFF = "off"

# JAX's defaults for the two thresholds; a flag at another value, or given in the
# environment, was set by the user and is left alone.
_THRESHOLDS: tuple[tuple[str, float, float], ...] = (
    ("jax_persistent_cache_min_compile_time_secs", 1.0, 0.0),
    ("jax_persistent_cache_min_entry_size_bytes", 0, -1),
)

_ENTRY_SUFFIX = "-cache"

_configured = False


class CacheWarning(UserWarning):
    """The persistent compilation cache could not be used; the run goes on without it."""


def _version_tag() -> str:
    try:
        package = importlib.metadata.version("membrane_jax")
    except importlib.metadata.PackageNotFoundError:
        package = "unknown"
    import jaxlib

    return f"{package}-jax{jax.__version__}-{jaxlib.__version__}"


def default_cache_dir(environ: Mapping[str, str] | None = None) -> str:
    """The cache directory used when neither the user nor JAX names one.

    **Arguments:**

    - `environ`: the environment to read (`os.environ` by default).

    **Returns:**

    `$XDG_CACHE_HOME/membrane_jax/<package>-jax<jax>-<jaxlib>` (versions filled in),
    with `~/.cache` for an unset or relative `XDG_CACHE_HOME`.
    """
    environ = os.environ if environ is None else environ
    base = environ.get("XDG_CACHE_HOME", "")
    if not os.path.isabs(base):
        base = os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "membrane_jax", _version_tag())


def requested_cache_dir(environ: Mapping[str, str] | None = None) -> str | None:
    """The package's own choice of cache directory, from the environment alone.

    **Arguments:**

    - `environ`: the environment to read (`os.environ` by default).

    **Returns:**

    None for `MEMBRANE_JAX_CACHE_DIR=off` (any case); else `$MEMBRANE_JAX_CACHE_DIR`
    made absolute (`~` expanded) when set and not empty; else `default_cache_dir()`.
    """
    environ = os.environ if environ is None else environ
    requested = environ.get(ENV_VAR, "").strip()
    if requested.lower() == OFF:
        return None
    if requested:
        return os.path.abspath(os.path.expanduser(requested))
    return default_cache_dir(environ)


def _problem_with(path: str) -> str | None:
    """Why `path` cannot hold the cache (created if missing), or None if it can."""
    try:
        os.makedirs(path, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        return f"{type(e).__name__}: {e.strerror or e}"
    return None


def _cache_all_programs() -> None:
    for name, jax_default, ours in _THRESHOLDS:
        if name.upper() in os.environ or getattr(jax.config, name) != jax_default:
            continue
        jax.config.update(name, ours)


def setup_cache() -> str | None:
    """Switch on JAX's persistent compilation cache for this process (see the module).

    Called by `import membrane_jax`; later calls do nothing and return the directory in
    use. Must run before the first compilation to take effect for it (JAX opens its
    cache once per process).

    **Returns:**

    The cache directory in use, or None when the cache is off.
    """
    global _configured
    if _configured:
        return cache_dir()
    _configured = True
    if not jax.config.jax_enable_compilation_cache:
        return None
    if jax.config.jax_compilation_cache_dir:
        _cache_all_programs()
        return cache_dir()
    path = requested_cache_dir()
    if path is None:
        return None
    problem = _problem_with(path)
    if problem is not None:
        warnings.warn(
            f"membrane_jax: the compilation cache directory {path} cannot be used "
            f"({problem}); running without the persistent cache, so every process "
            f"compiles its programs again. Set {ENV_VAR} to a writable directory, or to "
            f"'{OFF}'.",
            CacheWarning,
            stacklevel=2,
        )
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    _cache_all_programs()
    return path


def cache_dir() -> str | None:
    """The persistent compilation cache directory in use.

    **Returns:**

    The directory (the package's default, `$MEMBRANE_JAX_CACHE_DIR`, or the user's own
    `jax_compilation_cache_dir`), or None when the cache is off (`off`, an unusable
    directory, or `jax_enable_compilation_cache=False`).
    """
    if not jax.config.jax_enable_compilation_cache:
        return None
    return jax.config.jax_compilation_cache_dir or None


def cache_entries(path: str) -> list[str]:
    """The cache entry files in a cache directory (JAX's `<key>-cache` files), sorted.

    **Arguments:**

    - `path`: a cache directory.

    **Returns:**

    Their full paths; an empty list for a missing directory.
    """
    try:
        names = os.listdir(path)
    except OSError:
        return []
    return sorted(os.path.join(path, n) for n in names if n.endswith(_ENTRY_SUFFIX))


def _decompress(data: bytes) -> bytes:
    """Undo JAX's compression of an entry (zstd where JAX has it, else zlib)."""
    try:
        from jax._src.compilation_cache import decompress_executable
    except ImportError:  # another JAX layout: zlib, JAX's fallback
        return zlib.decompress(data)
    return decompress_executable(data)


def remove_damaged_entries(path: str) -> list[str]:
    """Delete the entries of a cache directory that cannot be read back.

    JAX never replaces an existing entry, so an entry cut short (a full disk, a process
    killed while writing) would otherwise cost a warning and a compilation in every
    process. An entry is damaged when it does not decompress (the compressed stream
    carries its own length and checksum).

    **Arguments:**

    - `path`: a cache directory.

    **Returns:**

    The paths removed.
    """
    removed = []
    for entry in cache_entries(path):
        try:
            with open(entry, "rb") as f:
                data = f.read()
        except OSError:
            continue
        try:
            ok = len(_decompress(data)) > 4
        except Exception:
            ok = False
        if not ok:
            try:
                os.unlink(entry)
            except OSError:
                continue
            removed.append(entry)
    return removed
