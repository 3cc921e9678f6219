"""Traced programs kept on disk as exported modules (`jax.export`), keyed by everything that shapes
them, so that a later process with the same setup skips Python tracing and lowering: it reads the
module back and XLA compiles it (loading it from the persistent compilation cache where that holds
it). Tracing is most of a large program's start-up (the whole comparison: about a minute of Python
on a small CPU, against seconds to read the module).

The key joins the setup the caller describes (the algorithm, env and run configs, which fix the
computation), the arguments' shapes and dtypes, a digest of this package's source and assets, the
versions of jax, jaxlib and MuJoCo, the backend and XLA's flags: any change to the code or the
setup makes a new module.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pathlib
import pickle
from typing import Any, Callable

import jax

PACKAGE = pathlib.Path(__file__).resolve().parent
ASSETS = PACKAGE.parent / "assets"


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """A digest of what a traced program depends on besides its arguments: this package's source,
    its assets, the library versions, the backend and XLA's flags."""
    from importlib.metadata import version

    h = hashlib.sha256()
    files = sorted(PACKAGE.rglob("*.py")) + (
        sorted(p for p in ASSETS.rglob("*") if p.is_file()) if ASSETS.is_dir() else []
    )
    for path in files:
        h.update(str(path.relative_to(PACKAGE.parent)).encode())
        h.update(path.read_bytes())
    for name in ("jax", "jaxlib", "mujoco", "mujoco-mjx"):
        h.update(f"{name}={version(name)}".encode())
    h.update(jax.default_backend().encode())
    h.update(jax.devices()[0].device_kind.encode())
    h.update(os.environ.get("XLA_FLAGS", "").encode())
    return h.hexdigest()


def _abstract(x) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(x.shape, x.dtype)


class Compiled:
    """A compiled program that takes and returns the pytrees the traced function did."""

    def __init__(self, compiled, out_tree):
        self.compiled, self.out_tree = compiled, out_tree

    def __call__(self, *args):
        return jax.tree.unflatten(self.out_tree, self.compiled(*jax.tree.leaves(args)))


def lowered(
    name: str, fn: Callable, args: tuple, setup: str, directory: pathlib.Path, donate: bool = False
) -> tuple[Any, Any, bool]:
    """`fn` at `args` (arrays or `jax.ShapeDtypeStruct`s), lowered: read from `directory` where a
    module of this `setup`, these argument shapes and this code was exported before, else traced,
    exported and written there. Returns (lowered, output treedef, whether it was read); compile
    the first and wrap it with the second in `Compiled`. `donate`: every argument's buffers."""
    leaves, in_tree = jax.tree.flatten(args)
    avals = [_abstract(x) for x in leaves]
    # the arguments' leaves by path, shape and dtype: a treedef's repr is not stable from one
    # process to the next (MJX's data carries static fields that print differently)
    paths = [jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_flatten_with_path(args)[0]]
    signature = repr([(path, a.shape, str(a.dtype)) for path, a in zip(paths, avals)])
    key = hashlib.sha256("\n".join([name, setup, signature, code_digest()]).encode()).hexdigest()
    path = directory / f"{name}-{key[:32]}.jaxexport"
    found = path.is_file()
    exp = out_tree = None
    if found:
        try:
            data, out_tree = pickle.loads(path.read_bytes())
            exp = jax.export.deserialize(data)
        except Exception:  # a damaged or foreign file: export again
            found = False
    if not found:
        trees = []

        def flat(*xs):
            out_leaves, tree = jax.tree.flatten(fn(*jax.tree.unflatten(in_tree, xs)))
            trees.append(tree)
            return tuple(out_leaves)

        exp = jax.export.export(jax.jit(flat))(*avals)
        out_tree = trees[-1]
        directory.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(pickle.dumps((exp.serialize(), out_tree)))
        os.replace(tmp, path)  # whole or not at all, for a process reading it at the same time
    donated = tuple(range(len(leaves))) if donate else ()
    return jax.jit(exp.call, donate_argnums=donated).lower(*avals), out_tree, found
