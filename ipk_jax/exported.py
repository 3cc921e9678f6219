"""Traced programs kept on disk as exported modules (`jax.export`), keyed by everything that shapes
them, so that a later process with the same setup skips Python tracing and lowering: it reads the
module back and XLA compiles it (loading it from the persistent compilation cache where that holds
it). Tracing is most of a large program's start-up (the whole comparison: about a minute of Python
on a small CPU, against seconds to read the module).

The key joins the setup the caller describes (the algorithm, env and run configs, which fix the
computation), the arguments' shapes and dtypes, a digest of this package's source and assets, the
versions of jax, jaxlib and MuJoCo, the backend and XLA's flags: any change to the code or the
setup makes a new module.

A file holds no Python objects (no pickle: a cache directory is no place for code to run from):
a format line, a JSON header (the payload's SHA-256, and the outputs' tree structure: the
arguments' own subtrees, and nodes by the names of classes already imported), then
`jax.export`'s serialized module. A program whose outputs cannot be so described (an init whose
state holds MJX's static arrays) is not kept: it is traced each time. A file whose digest or
structure does not check out is traced and written again; none is read from a directory that
other users could write.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import pathlib
import sys
from typing import Any, Callable

import jax
import numpy as np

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


FORMAT = b"ipk-jax exported module 1\n"


class Undescribed(ValueError):
    """A tree structure the header cannot describe: a node whose class is not importable by name,
    or whose static data is not plain JSON."""


def _plain(value: Any) -> Any:
    """A node's static data as JSON, tuples tagged (they must come back as tuples)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, tuple):
        return {"tuple": [_plain(v) for v in value]}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic) and value.dtype.kind in "biuf":
        return {"numpy": value.dtype.str, "value": value.item()}
    raise Undescribed(f"static data of type {type(value).__name__}")


def _unplain(value: Any) -> Any:
    if isinstance(value, dict) and "numpy" in value:
        return np.dtype(value["numpy"]).type(value["value"])
    if isinstance(value, dict):
        return tuple(_unplain(v) for v in value["tuple"])
    if isinstance(value, list):
        return [_unplain(v) for v in value]
    return value


def _loaded_class(name: str) -> type:
    """The class `module:qualname` names, among the modules already imported (none is imported
    for a file's sake); KeyError if there is none."""
    module, _, qualname = name.partition(":")
    found: Any = sys.modules[module]
    for part in qualname.split("."):
        found = getattr(found, part, None)
    if not isinstance(found, type):
        raise KeyError(name)
    return found


def _subtrees(treedef, depth: int = 3) -> list:
    """`treedef` and its subtrees down to `depth` levels: what an output may give back of the arguments."""
    found = [treedef]
    if depth and treedef.node_data() is not None:
        for child in treedef.children():
            found += _subtrees(child, depth - 1)
    return found


def describe(treedef, known: list) -> Any:
    """JSON of `treedef`: {"known": i} for a subtree equal to `known[i]` (an argument's: a state
    whose static data is not JSON, MJX's), "*" a leaf, else {"node": "module:qualname" of its
    class (or "None"), "aux": its static data, "of": its children}. Undescribed where that would
    not come back."""
    for index, tree in enumerate(known):
        if treedef == tree:
            return {"known": index}
    data = treedef.node_data()
    if data is None:
        return "*"
    kind, aux = data
    if kind is type(None):
        name = "None"
    else:
        name = f"{kind.__module__}:{kind.__qualname__}"
        try:
            if _loaded_class(name) is not kind:
                raise KeyError(name)
        except KeyError:
            raise Undescribed(f"an output node of class {kind.__qualname__}") from None
    return {"node": name, "aux": _plain(aux), "of": [describe(child, known) for child in treedef.children()]}


def structure(description: Any, known: list):
    """The treedef `description` (`describe`) describes. Only a class registered as a pytree node
    can be one of its nodes (JAX refuses any other)."""
    if description == "*":
        return jax.tree.structure(0)
    if "known" in description:
        return known[description["known"]]
    kind = type(None) if description["node"] == "None" else _loaded_class(description["node"])
    children = [structure(child, known) for child in description["of"]]
    node = (kind, _unplain(description["aux"]))
    return jax.tree_util.PyTreeDef.from_node_data_and_children(jax.tree_util.default_registry, node, children)


def encoded(serialized: bytes, out_description: Any) -> bytes:
    header = {"sha256": hashlib.sha256(serialized).hexdigest(), "out": out_description}
    return FORMAT + json.dumps(header).encode() + b"\n" + serialized


def decoded(data: bytes) -> tuple[bytes, Any]:
    """(serialized module, output description) of a file's bytes; ValueError for one that is not
    whole (its digest) or not this format."""
    if not data.startswith(FORMAT):
        raise ValueError("not an exported module of this format")
    header, sep, serialized = data[len(FORMAT) :].partition(b"\n")
    if not sep:
        raise ValueError("cut off")
    header = json.loads(header)
    if hashlib.sha256(serialized).hexdigest() != header.get("sha256"):
        raise ValueError("its digest does not match: damaged")
    return serialized, header["out"]


def lowered(
    name: str, fn: Callable, args: tuple, setup: str, directory: pathlib.Path, donate: bool = False
) -> tuple[Any, Any, bool]:
    """`fn` at `args` (arrays or `jax.ShapeDtypeStruct`s), lowered: read from `directory` where a
    module of this `setup`, these argument shapes and this code was exported before, else traced,
    exported and written there (where its outputs' structure can be written: `describe`). Returns
    (lowered, output treedef, whether it was read); compile the first and wrap it with the second
    in `Compiled`. `donate`: every argument's buffers. A file that is damaged or cannot be lowered
    is traced again; none is read from a directory that other users could write."""
    from ipk_jax.compile_cache import others_can_write

    leaves, in_tree = jax.tree.flatten(args)
    avals = [_abstract(x) for x in leaves]
    known = _subtrees(in_tree)
    donated = tuple(range(len(leaves))) if donate else ()
    # the arguments' leaves by path, shape and dtype: a treedef's repr is not stable from one
    # process to the next (MJX's data carries static fields that print differently)
    paths = [jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_flatten_with_path(args)[0]]
    signature = repr([(path, a.shape, str(a.dtype)) for path, a in zip(paths, avals)])
    key = hashlib.sha256("\n".join([name, setup, signature, code_digest()]).encode()).hexdigest()
    path = directory / f"{name}-{key[:32]}.jaxexport"
    if path.is_file() and others_can_write(directory) is None:
        try:
            serialized, description = decoded(path.read_bytes())
            exp = jax.export.deserialize(bytearray(serialized))
            low = jax.jit(exp.call, donate_argnums=donated).lower(*avals)
            out_tree = structure(description, known)
            if out_tree.num_leaves != len(exp.out_avals):
                raise ValueError("its outputs do not match their structure")
            return low, out_tree, True
        except Exception:  # a damaged or foreign file: export again
            pass
    trees = []

    def flat(*xs):
        out_leaves, tree = jax.tree.flatten(fn(*jax.tree.unflatten(in_tree, xs)))
        trees.append(tree)
        return tuple(out_leaves)

    exp = jax.export.export(jax.jit(flat))(*avals)
    out_tree = trees[-1]
    try:
        description = describe(out_tree, known)
    except Undescribed:
        description = None  # not kept: traced again next time
    if description is not None:
        directory.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(encoded(exp.serialize(), description))
        os.replace(tmp, path)  # whole or not at all, for a process reading it at the same time
    return jax.jit(exp.call, donate_argnums=donated).lower(*avals), out_tree, False
