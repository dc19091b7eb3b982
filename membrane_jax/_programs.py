"""Traced programs kept between processes (`jax.export`).

JAX's persistent compilation cache (`_cache`) keeps XLA's compiled code, but every
process still traces and lowers the solver's programs before it can look them up: for
the default `membrane-jax solve` that is seconds, the larger part of a warm start. The
large programs of the host-side paths (the batch driver's cold and warm batches, the
curve points and the fit's Levenberg-Marquardt program) are therefore also kept as
exported StableHLO (`jax.export`), next to the compiled code, in
`<cache directory>/programs/`: a later process with the same inputs' shapes loads the
exported program, skips tracing and lowering, and finds its compiled code in the
persistent cache.

- A program's key is a digest of the function's name, its static arguments, the
  structure, shapes and dtypes of its other arguments, the platform, the versions of
  JAX, jaxlib, equinox, lineax, optimistix and diffrax, and the package's source, so a
  changed source or library never loads a stale program.
- Only calls with concrete inputs use it (under `jit`, `grad` or `vmap` the wrapped
  function is called as it is), and only while the compilation cache is on
  (`MEMBRANE_JAX_CACHE_DIR=off` switches both off).
- Files are written whole and renamed into place, so concurrent processes never read a
  partial one; an unreadable or damaged file is exported again and replaced; a program
  that cannot be exported (or a directory that cannot be written) runs as a plain
  `jit` call. Nothing here changes a result: the exported program is the same
  computation as the traced one (tested in `tests/test_cache.py`).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import os
import pickle
import re
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import numpy as np

from . import _cache

SUBDIR = "programs"
_SUFFIX = ".jaxexport"
_LIBRARIES = ("jax", "jaxlib", "equinox", "lineax", "optimistix", "diffrax", "numpy")
# Settings read while tracing, which change the traced program: equinox's error mode,
# the fit's verbose solver.
_TRACE_ENVIRONMENT = ("EQX_ON_ERROR", "EQX_ON_ERROR_BREAKPOINT_FRAMES", "MEMBRANE_JAX_FIT_VERBOSE")

# The lane widths of the batched programs (the solver's chunks, the guess's decay
# number, the derivative): a batch runs in chunks of these widths only (`chunk_plan`),
# so that every batch size runs one of three programs per configuration. Each width is
# a program of its own (a solver chunk: 15-25 s to compile here); padding to a power of
# two instead, batches of 1 to 64 lanes needed seven.
WIDTHS = (1, 16, 64)


def width_for(lanes: int, widths: tuple[int, ...] = WIDTHS) -> int:
    """The smallest of `widths` that holds `lanes` (the largest if none does)."""
    return next((w for w in widths if w >= lanes), widths[-1])


def chunk_plan(n: int, widths: tuple[int, ...] = WIDTHS):
    """`(start, stop, width)` of the chunks that cover `n` lanes, each `width` one of
    `widths` (`stop - start <= width`, the rest padded): full chunks of the largest
    width; a remainder that fills more than three quarters of it in one more; any
    other in chunks of the middle width (or in one lane)."""
    top = widths[-1]
    start = 0
    while start < n:
        rest = n - start
        if rest >= top or 4 * rest > 3 * top:
            width = top
        else:
            width = width_for(rest, widths[:-1]) if len(widths) > 1 else top
        stop = min(n, start + width)
        yield start, stop, width
        start = stop


def pad_lanes(v, start: int, stop: int, width: int):
    """Lanes `start:stop` of `v` (leading axis) padded to `width` by repeating the last
    (in NumPy for a NumPy array: no device operation, nothing to compile)."""
    xp = np if isinstance(v, np.ndarray) else jax.numpy
    return xp.concatenate([v[start:stop], xp.repeat(v[stop - 1 : stop], width - (stop - start), axis=0)])


def padded_chunks(n: int, *arrays):
    """`(start, stop, chunk)` per chunk of `chunk_plan(n)`: `chunk` the arrays' lanes
    `start:stop`, each padded to the chunk's width (`pad_lanes`)."""
    for start, stop, width in chunk_plan(n):
        yield start, stop, [pad_lanes(v, start, stop, width) for v in arrays]


# In this process: key -> (callable on flat leaves, output structure), or None where
# the program could not be exported.
_loaded: dict[str, tuple[Callable, jax.tree_util.PyTreeDef] | None] = {}


@functools.cache
def _environment_tag() -> bytes:
    """The package's source, the libraries' versions and the settings that change a
    traced program (`_TRACE_ENVIRONMENT`, float64), as bytes for the key."""
    h = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    for name in _LIBRARIES:
        try:
            h.update(f"{name}={importlib.metadata.version(name)};".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{name}=?;".encode())
    for name in _TRACE_ENVIRONMENT:
        h.update(f"{name}={os.environ.get(name, '')};".encode())
    h.update(f"x64={jax.config.jax_enable_x64};".encode())
    return h.digest()


def program_dir() -> str | None:
    """The directory of exported programs, or None when the compilation cache is off."""
    root = _cache.cache_dir()
    return None if root is None else os.path.join(root, SUBDIR)


def _is_concrete(leaf) -> bool:
    return not isinstance(leaf, jax.core.Tracer)


def _dtype(leaf) -> np.dtype:
    """`leaf`'s dtype (an array's own: NumPy deprecates `result_type` of a JAX array)."""
    dtype = getattr(leaf, "dtype", None)
    return np.dtype(dtype) if dtype is not None else np.result_type(leaf)


def _strong(leaf):
    """`leaf` as a strong-typed array: the JAX array it is, or a NumPy one (a weak-typed
    JAX array, a Python scalar in practice, is copied to NumPy: no device operation)."""
    if isinstance(leaf, jax.Array) and not leaf.weak_type:
        return leaf
    return np.asarray(leaf, dtype=_dtype(leaf))


def _platform(leaves) -> str:
    for leaf in leaves:
        if isinstance(leaf, jax.Array):
            return next(iter(leaf.devices())).platform
    return jax.default_backend()


def _dummy(treedef):
    """An object of the given structure with integer leaves (picklable, so the
    structure can be rebuilt in another process without tracing)."""
    return jax.tree_util.tree_unflatten(treedef, list(range(treedef.num_leaves)))


# Keys computed in this process, by what they are a digest of (the digest pickles the
# static arguments: about 1 ms a call, a large part of a small solve's host time).
_keys: dict = {}


def _key(fn, static, in_def, leaves, platform: str) -> str:
    try:
        memo = (fn, static[0], tuple(sorted(static[1].items())), static[2], in_def, platform,
                tuple((np.shape(v), _dtype(v)) for v in leaves))
        key = _keys.get(memo)
    except TypeError:  # an unhashable static argument: no memo
        return _digest(fn, static, in_def, leaves, platform)
    if key is None:
        key = _keys[memo] = _digest(fn, static, in_def, leaves, platform)
    return key


def _digest(fn, static, in_def, leaves, platform: str) -> str:
    h = hashlib.sha256(_environment_tag())
    h.update(f"{fn.__module__}.{getattr(fn, '__qualname__', fn)}|{platform}|".encode())
    h.update(pickle.dumps((static, _dummy(in_def)), protocol=4))
    for leaf in leaves:
        h.update(f"{np.shape(leaf)}:{_dtype(leaf)};".encode())
    return h.hexdigest()[:40]


def _load(path: str, name: str):
    with open(path, "rb") as f:
        record = pickle.load(f)
    exported = jax.export.deserialize(bytearray(record["exported"]))
    return _callable(exported, name), jax.tree_util.tree_structure(record["out"])


def _store(path: str, exported, out_def) -> None:
    record = {"exported": bytes(exported.serialize()), "out": _dummy(out_def)}
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=_SUFFIX, dir=os.path.dirname(path))
    try:
        with os.fdopen(fd, "wb") as f:
            pickle.dump(record, f, protocol=4)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _merge(static, n_args: int, dyn_args) -> list:
    """The positional arguments: the static ones (`(index, value)` pairs) put back
    among the others."""
    fixed = dict(static)
    rest = iter(dyn_args)
    return [fixed[i] if i in fixed else next(rest) for i in range(n_args)]


def _export(fn, static, in_def, leaves, platform: str):
    out_def = None
    static_pos, static_kw, n_args = static

    def flat(*dyn):
        nonlocal out_def
        args, kwargs = jax.tree_util.tree_unflatten(in_def, list(dyn))
        out = fn(*_merge(static_pos, n_args, args), **static_kw, **kwargs)
        out_leaves, out_def = jax.tree_util.tree_flatten(out)
        return out_leaves

    flat.__name__ = flat.__qualname__ = getattr(fn, "__name__", "program")
    specs = [jax.ShapeDtypeStruct(np.shape(v), _dtype(v)) for v in leaves]
    # JAX's serialization guards custom calls (LAPACK's, here) for programs read by
    # other versions; the key holds the exact jaxlib version, so none is; host
    # callbacks (whose address would be stale in another process) are refused below.
    exported = jax.export.export(
        jax.jit(flat), platforms=(platform,), disabled_checks=[jax.export.DisabledSafetyCheck.custom_call("ALL")]
    )(*specs)
    if re.search(r"custom_call @\w*callback", exported.mlir_module()):
        raise ValueError("the program has a host callback")
    return exported, out_def


def _callable(exported, name: str) -> Callable:
    def program(*leaves):
        return exported.call(*leaves)

    # Its tracing is a call of the exported module (milliseconds), named apart.
    program.__name__ = program.__qualname__ = name + "__exported"
    return jax.jit(program)


def persistent(fn: Callable, static_argnums: Sequence[int] = (), static_argnames: Sequence[str] = ()) -> Callable:
    """`fn` (a `jax.jit`-ed function), whose concrete calls run an exported program kept
    between processes (see the module docstring).

    **Arguments:**

    - `fn`: the jitted function.
    - `static_argnums`, `static_argnames`: its static arguments (hashable, and picklable
      for the key).

    **Returns:**

    A function with `fn`'s signature and results.
    """
    static_argnums = tuple(static_argnums)
    static_argnames = tuple(static_argnames)

    @functools.wraps(fn)
    def call(*args, **kwargs):
        static = (
            tuple((i, args[i]) for i in static_argnums if i < len(args)),
            {k: kwargs[k] for k in static_argnames if k in kwargs},
            len(args),
        )
        dyn = (
            tuple(v for i, v in enumerate(args) if i not in static_argnums),
            {k: v for k, v in kwargs.items() if k not in static_argnames},
        )
        leaves, in_def = jax.tree_util.tree_flatten(dyn)
        if not all(_is_concrete(v) for v in leaves):
            return fn(*args, **kwargs)
        # Strong-typed inputs, as the exported program takes them, whether or not it
        # runs: a weak-typed array (e.g. `jnp.asarray(1.0)`) or a Python scalar where
        # another call passes a NumPy one would make `jit` trace and compile it again.
        arrays = [_strong(v) for v in leaves]
        directory = program_dir()
        entry = None
        if directory is not None:
            platform = _platform(arrays)
            key = _key(fn, static, in_def, arrays, platform)
            keys.add(key)
            if key not in _loaded:
                path = os.path.join(directory, key + _SUFFIX)
                _loaded[key] = _obtain(fn, static, in_def, arrays, platform, path)
            entry = _loaded[key]
        if entry is None:
            dyn_args, dyn_kwargs = jax.tree_util.tree_unflatten(in_def, arrays)
            return fn(*_merge(static[0], static[2], dyn_args), **static[1], **dyn_kwargs)
        program, out_def = entry
        return jax.tree_util.tree_unflatten(out_def, program(*arrays))

    def cache_size() -> int:
        """Programs compiled in this process for `fn`, traced or exported (as `jit`'s)."""
        exported = sum(e[0]._cache_size() for k, e in _loaded.items() if e is not None and k in keys)
        return fn._cache_size() + exported

    keys: set[str] = set()
    call._cache_size = cache_size
    return call


def _obtain(fn, static, in_def, leaves, platform: str, path: str):
    """The program at `path`, or a fresh export written there; None if it cannot be
    exported."""
    name = getattr(fn, "__name__", "program")
    if os.path.exists(path):
        try:
            return _load(path, name)
        except Exception:  # damaged or from an incompatible writer: export it again
            pass
    try:
        exported, out_def = _export(fn, static, in_def, leaves, platform)
    except Exception:  # e.g. a host callback, which cannot be exported: a plain call
        return None
    try:
        _store(path, exported, out_def)
    except Exception:  # unwritable or full: the export still serves this process
        pass
    return _callable(exported, name), out_def
