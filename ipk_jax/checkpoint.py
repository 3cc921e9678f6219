"""Checkpoints for exact resume: any JAX pytree (typed PRNG keys included) saved bit-for-bit with orbax.

Layout of `directory` (one writer per directory is assumed):

    <step>/            a committed checkpoint; the name is the step as a decimal integer
        state/         orbax StandardCheckpointer output: a flat dict {"000000": array, ...}
        manifest.json  per leaf: tree path, shape, dtype, key impl and the SHA-256 of its bytes;
                       lets restore explain mismatches and verify every array it reads
        metadata.json  the caller's metadata (epoch, env steps, config hash, ...)
        COMMITTED      written last: JSON with the step and the SHA-256 of manifest.json and
                       metadata.json; a `<step>/` without it is never used
    tmp-<step>-<pid>/  a checkpoint being written; renamed to `<step>/` with os.replace when complete

Verified restore: a step whose COMMITTED, manifest or metadata does not match its checksum, whose
files are missing or unreadable, or whose arrays do not hash to the manifest's checksums is damaged.
`restore` without an explicit step skips damaged steps (printing one line naming each, on stderr)
and uses the newest intact one; when none is intact it raises CheckpointCorruptError listing why.
Checkpoints of format 1 (written before checksums existed) are restored with a warning that they
cannot be verified.

Why not hand the pytree to orbax as is: orbax cannot save typed keys (`key<fry>`) or zero-size arrays,
and its own errors on a structure mismatch do not say which leaf differs. So the pytree is flattened
here, keys go through `jax.random.key_data` / `jax.random.wrap_key_data`, and the manifest is checked
against the template before orbax reads anything.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import pathlib
import shutil
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ipk_jax.records import atomic_write_text, disk_full, no_space, to_jsonable

PyTree = Any

FORMAT_VERSION = 2
_UNVERIFIED_FORMATS = (1,)  # no checksums: restored with a warning
_STATE = "state"
_MANIFEST = "manifest.json"
_METADATA = "metadata.json"
_COMMITTED = "COMMITTED"
_TMP_PREFIX = "tmp-"


class CheckpointNotFoundError(FileNotFoundError):
    """The directory holds no (complete) checkpoint, or not the requested step."""


class CheckpointMismatchError(ValueError):
    """The template's tree structure, shapes or dtypes differ from the saved checkpoint's."""


class CheckpointCorruptError(RuntimeError):
    """A checkpoint step is damaged (a checksum differs, a file is missing, truncated or unreadable),
    or, from `restore` without a step, no step in the directory is intact."""


# --------------------------------------------------------------------------------------------
# orbax, quiet


_library_logs = False  # `show_library_logs`: orbax's own logs and its threads' late errors reach stderr


def show_library_logs(show: bool = True) -> None:
    """Let orbax's (absl) logs and the errors its threads raise after a failed read or write reach
    stderr (`python -m ipk_jax.train --verbose`); by default a failure is said once, in this
    module's words (the damaged step named, or `DiskFull`)."""
    global _library_logs
    _library_logs = show


def _late_loop_error(unraisable) -> bool:
    """Whether an unraisable error is orbax's: TensorStore's callbacks reaching the asyncio loop
    that orbax closed after a failed read or write ("Event loop is closed")."""
    return isinstance(unraisable.exc_value, RuntimeError) and str(unraisable.exc_value) == "Event loop is closed"


def _orbax():
    """orbax.checkpoint (a slow import: only when a checkpoint is read or written), its absl logs
    and its late asyncio errors kept off stderr unless `show_library_logs`."""
    import logging

    import orbax.checkpoint as ocp

    logging.getLogger("absl").setLevel(logging.NOTSET if _library_logs else logging.CRITICAL + 1)  # orbax's logger
    if not getattr(sys.unraisablehook, "drops_late_loop_errors", False):  # once (and again if replaced)
        hook = sys.unraisablehook

        def quiet(unraisable):
            if _library_logs or not _late_loop_error(unraisable):
                hook(unraisable)

        quiet.drops_late_loop_errors = True
        sys.unraisablehook = quiet
    return ocp


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def array_sha256(value: np.ndarray) -> str:
    """SHA-256 of an array's bytes in C order (shape and dtype are checked separately)."""
    flat = np.ascontiguousarray(value).reshape(-1)
    return hashlib.sha256(flat.view(np.uint8).data).hexdigest()


# --------------------------------------------------------------------------------------------
# leaves <-> manifest


def _is_key_dtype(dtype: Any) -> bool:
    return jnp.issubdtype(dtype, jax.dtypes.prng_key)


def _leaf_spec(leaf: Any) -> dict:
    """Shape and dtype of a concrete or abstract leaf, as the manifest records them."""
    dtype = getattr(leaf, "dtype", None)
    shape = getattr(leaf, "shape", None)
    if dtype is None or shape is None:  # a Python scalar
        arr = np.asarray(leaf)
        dtype, shape = arr.dtype, arr.shape
    return {"shape": [int(s) for s in shape], "dtype": str(dtype)}


def _to_host(leaf: Any) -> tuple[np.ndarray, str | None]:
    """The leaf as a numpy array (raw key data for typed keys) and its key impl name, if a key."""
    dtype = getattr(leaf, "dtype", None)
    if dtype is not None and _is_key_dtype(dtype):
        impl = str(jax.random.key_impl(leaf))
        return np.asarray(jax.device_get(jax.random.key_data(leaf))), impl
    return np.asarray(jax.device_get(leaf)), None


def _flatten(tree: PyTree) -> tuple[list[str], list[Any], Any]:
    paths_leaves, treedef = jax.tree_util.tree_flatten_with_path(tree)
    paths = [jax.tree_util.keystr(p) for p, _ in paths_leaves]
    return paths, [leaf for _, leaf in paths_leaves], treedef


def _leaf_name(i: int) -> str:
    return f"{i:06d}"


def _check_template(saved: list[dict], paths: list[str], leaves: list[Any], step: int) -> None:
    """Raise CheckpointMismatchError naming every path, shape and dtype that differs."""
    saved_paths = [e["path"] for e in saved]
    problems: list[str] = []
    if saved_paths != paths:
        have, want = set(paths), set(saved_paths)
        missing = [p for p in saved_paths if p not in have]
        extra = [p for p in paths if p not in want]
        if missing:
            problems.append(f"in checkpoint but not in template: {missing}")
        if extra:
            problems.append(f"in template but not in checkpoint: {extra}")
        if not missing and not extra:
            problems.append("same leaves in a different order (tree structure differs)")
    else:
        for entry, leaf in zip(saved, leaves):
            spec = _leaf_spec(leaf)
            if spec["shape"] != entry["shape"] or spec["dtype"] != entry["dtype"]:
                problems.append(
                    f"{entry['path'] or '<root>'}: checkpoint {entry['dtype']}{entry['shape']}, "
                    f"template {spec['dtype']}{spec['shape']}"
                )
    if problems:
        raise CheckpointMismatchError(f"template does not match checkpoint step {step}:\n  " + "\n  ".join(problems))


def _from_host(value: np.ndarray, entry: dict, template_leaf: Any) -> Any:
    """Give a restored numpy array the template leaf's kind: typed key, jax array, numpy or scalar."""
    if entry.get("key_impl") is not None:
        data = jnp.asarray(value)
        sharding = getattr(template_leaf, "sharding", None)
        if sharding is not None:
            data = jax.device_put(data, sharding)
        return jax.random.wrap_key_data(data, impl=entry["key_impl"])
    if isinstance(template_leaf, (jax.Array, jax.ShapeDtypeStruct)):
        sharding = getattr(template_leaf, "sharding", None)
        return jax.device_put(value, sharding) if sharding is not None else jnp.asarray(value)
    if isinstance(template_leaf, (np.ndarray, np.generic)):
        return value if isinstance(template_leaf, np.ndarray) else value[()]
    if isinstance(template_leaf, (bool, int, float, complex)):
        return type(template_leaf)(value.item())
    return jnp.asarray(value)


# --------------------------------------------------------------------------------------------
# directory bookkeeping


def _step_dir(directory: pathlib.Path, step: int) -> pathlib.Path:
    return directory / str(step)


def _fsync_path(path: pathlib.Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_tree(root: pathlib.Path) -> None:
    """Flush every file and folder under root, so the rename commits data that is on disk."""
    for dirpath, _, filenames in os.walk(root):
        for name in filenames:
            _fsync_path(pathlib.Path(dirpath) / name)
        _fsync_path(pathlib.Path(dirpath))


def all_steps(directory: str | os.PathLike) -> list[int]:
    """Steps of the complete checkpoints in `directory`, oldest first (tmp and partial dirs skipped)."""
    directory = pathlib.Path(directory)
    if not directory.is_dir():
        return []
    steps = []
    for child in directory.iterdir():
        if child.name.isdigit() and (child / _COMMITTED).is_file():
            steps.append(int(child.name))
    return sorted(steps)


def uncommitted_steps(directory: str | os.PathLike) -> list[int]:
    """Steps whose folder exists but lacks its commit marker (a save that did not finish)."""
    directory = pathlib.Path(directory)
    if not directory.is_dir():
        return []
    return sorted(
        int(c.name) for c in directory.iterdir() if c.name.isdigit() and c.is_dir() and not (c / _COMMITTED).is_file()
    )


def latest_step(directory: str | os.PathLike) -> int | None:
    """Newest complete checkpoint's step, or None when there is none."""
    steps = all_steps(directory)
    return steps[-1] if steps else None


def _resolve_step(directory: pathlib.Path, step: int | None) -> int:
    steps = all_steps(directory)
    if not steps:
        raise CheckpointNotFoundError(f"no complete checkpoint in {directory}")
    if step is None:
        return steps[-1]
    if step not in steps:
        raise CheckpointNotFoundError(f"no checkpoint for step {step} in {directory}; have {steps}")
    return step


def _prune(directory: pathlib.Path, keep: int | None, just_saved: int) -> None:
    """Delete all but the `keep` highest steps; the one just written always stays."""
    if keep is None:
        return
    steps = all_steps(directory)
    survivors = set(steps[-keep:]) | {just_saved}
    for s in steps:
        if s not in survivors:
            shutil.rmtree(_step_dir(directory, s), ignore_errors=True)


def remove_leftovers(directory: str | os.PathLike) -> list[str]:
    """Remove what a killed save or prune left behind (one writer per directory, so none is in
    progress): `tmp-*` folders, and step folders without their commit marker older than the newest
    committed step (half deleted by a prune: a save only ever renames a complete folder into
    place). A newer uncommitted step is left for `restore` to name. Returns the names removed."""
    directory = pathlib.Path(directory)
    newest = latest_step(directory)
    gone = [child for child in directory.iterdir() if child.is_dir() and child.name.startswith(_TMP_PREFIX)]
    gone += [_step_dir(directory, s) for s in uncommitted_steps(directory) if newest is not None and s < newest]
    for child in gone:
        shutil.rmtree(child, ignore_errors=True)
    return [child.name for child in gone]


def _remove_tree(folder: pathlib.Path, tries: int = 8) -> None:
    """Remove `folder`, again while writes still in flight bring files back (TensorStore's after
    a failed save: a full disk), waiting a little longer each time (about 2.5 s in all)."""
    import time

    for attempt in range(tries):
        shutil.rmtree(folder, ignore_errors=True)
        if not folder.exists():
            return
        time.sleep(0.01 * 2**attempt)


def _bytes_needed(directory: pathlib.Path, arrays: dict[str, np.ndarray], metadata_text: str) -> int:
    """About what a step takes on disk: the newest committed step's size (orbax compresses the
    arrays), or without one the arrays' bytes and the metadata's."""
    newest = latest_step(directory)
    if newest is None:
        return sum(a.nbytes for a in arrays.values()) + len(metadata_text)
    return sum(p.stat().st_size for p in _step_dir(directory, newest).rglob("*") if p.is_file())


# --------------------------------------------------------------------------------------------
# public API


def save(
    directory: str | os.PathLike,
    step: int,
    state: PyTree,
    metadata: dict | None = None,
    keep: int | None = 3,
) -> pathlib.Path:
    """Write `state` (and JSON `metadata`) as checkpoint `step`; return its folder.

    Synchronous: when this returns the checkpoint is complete, flushed and visible to `latest_step`.
    Atomic: everything is written to `tmp-<step>-<pid>/` and renamed into place; a crash before the
    rename leaves only a tmp dir, which `latest_step` ignores and the next `save` deletes.
    Saving an existing step replaces it. Afterwards only the `keep` highest steps remain
    (None keeps all), plus the one just written.
    """
    ocp = _orbax()

    if int(step) != step or step < 0:
        raise ValueError(f"step must be a non-negative integer, got {step!r}")
    step = int(step)
    if keep is not None and keep < 1:
        raise ValueError(f"keep must be >= 1 or None, got {keep!r}")
    directory = pathlib.Path(directory).absolute()
    directory.mkdir(parents=True, exist_ok=True)
    remove_leftovers(directory)

    paths, leaves, treedef = _flatten(state)
    arrays: dict[str, np.ndarray] = {}
    entries: list[dict] = []
    for i, (path, leaf) in enumerate(zip(paths, leaves)):
        host, impl = _to_host(leaf)
        entries.append(
            {
                "path": path,
                **_leaf_spec(leaf),
                "key_impl": impl,
                "stored_shape": list(host.shape),
                "stored_dtype": str(host.dtype),
                "stored": host.size > 0,  # orbax refuses zero-size arrays; the manifest describes them
                "sha256": array_sha256(host),
            }
        )
        if host.size > 0:
            arrays[_leaf_name(i)] = host

    manifest = {
        "format_version": FORMAT_VERSION,
        "step": step,
        "saved_at": _dt.datetime.now().isoformat(timespec="seconds"),
        "treedef": str(treedef),
        "leaves": entries,
    }
    metadata_text = json.dumps(to_jsonable(metadata or {}), indent=2) + "\n"  # fail before writing

    tmp = directory / f"{_TMP_PREFIX}{step}-{os.getpid()}"
    try:
        tmp.mkdir()
        if arrays:
            checkpointer = ocp.Checkpointer(ocp.StandardCheckpointHandler())
            try:
                checkpointer.save(tmp / _STATE, args=ocp.args.StandardSave(arrays))
            finally:
                checkpointer.close()
        manifest_text = json.dumps(manifest, indent=1) + "\n"
        atomic_write_text(tmp / _MANIFEST, manifest_text)
        atomic_write_text(tmp / _METADATA, metadata_text)
        committed = {
            "step": step,
            "manifest_sha256": _sha256(manifest_text.encode("utf-8")),
            "metadata_sha256": _sha256(metadata_text.encode("utf-8")),
        }
        atomic_write_text(tmp / _COMMITTED, json.dumps(committed) + "\n")
        _fsync_tree(tmp)
    except BaseException as err:
        _remove_tree(tmp)
        if no_space(err):  # the previous steps are untouched: nothing is renamed or pruned before this
            raise disk_full(directory, _bytes_needed(directory, arrays, metadata_text)) from None
        raise

    final = _step_dir(directory, step)
    if final.exists():  # replacing a step: move the old one aside first (os.replace needs an empty target)
        aside = directory / f"{_TMP_PREFIX}old-{step}-{os.getpid()}"
        os.replace(final, aside)
        os.replace(tmp, final)
        shutil.rmtree(aside, ignore_errors=True)
    else:
        os.replace(tmp, final)
    _fsync_path(directory)
    _prune(directory, keep, step)
    return final


# --------------------------------------------------------------------------------------------
# verification


def _damaged(directory: pathlib.Path, step: int, reason: str) -> CheckpointCorruptError:
    return CheckpointCorruptError(f"checkpoint step {step} in {directory} is damaged: {reason}")


def _read_file(folder: pathlib.Path, name: str, directory: pathlib.Path, step: int) -> bytes:
    try:
        return (folder / name).read_bytes()
    except OSError as err:
        raise _damaged(directory, step, f"{name} unreadable ({type(err).__name__}: {err.strerror or err})") from None


def _parse_json(data: bytes, name: str, directory: pathlib.Path, step: int) -> Any:
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as err:
        raise _damaged(directory, step, f"{name} is not valid JSON ({err})") from None


def _read_step_files(directory: pathlib.Path, step: int) -> tuple[dict, dict, bool]:
    """(manifest, metadata, verified) of a committed step, their checksums checked.

    `verified` is False for a format-1 checkpoint (no checksums). Raises CheckpointCorruptError."""
    folder = _step_dir(directory, step)
    committed_bytes = _read_file(folder, _COMMITTED, directory, step)
    manifest_bytes = _read_file(folder, _MANIFEST, directory, step)
    metadata_bytes = _read_file(folder, _METADATA, directory, step)
    committed_text = committed_bytes.decode("utf-8", errors="replace").strip()
    if committed_text == str(step):  # format 1: COMMITTED held the step only
        committed = None
    else:
        committed = _parse_json(committed_bytes, _COMMITTED, directory, step)
        if not isinstance(committed, dict) or committed.get("step") != step:
            raise _damaged(directory, step, f"{_COMMITTED} does not name step {step}")
        for name, data, key in (
            (_MANIFEST, manifest_bytes, "manifest_sha256"),
            (_METADATA, metadata_bytes, "metadata_sha256"),
        ):
            if committed.get(key) != _sha256(data):
                raise _damaged(directory, step, f"{name} does not match its checksum in {_COMMITTED}")
    manifest = _parse_json(manifest_bytes, _MANIFEST, directory, step)
    metadata = _parse_json(metadata_bytes, _METADATA, directory, step)
    if not isinstance(manifest, dict) or not isinstance(manifest.get("leaves"), list):
        raise _damaged(directory, step, f"{_MANIFEST} has no leaf list")
    version = manifest.get("format_version")
    if committed is None:
        if version not in _UNVERIFIED_FORMATS:
            raise _damaged(directory, step, f"{_COMMITTED} holds no checksums but {_MANIFEST} says format {version}")
        return manifest, metadata, False
    if version != FORMAT_VERSION:  # the checksum matched: a real format difference, not damage
        raise CheckpointMismatchError(f"checkpoint {folder} has format {version}, expected {FORMAT_VERSION}")
    return manifest, metadata, True


def _load_arrays(directory: pathlib.Path, step: int, entries: list[dict], verified: bool) -> list[np.ndarray]:
    """The stored arrays of a step as numpy (zeros for zero-size leaves), each checked against its
    checksum when `verified`. Raises CheckpointCorruptError naming the leaf or the failure."""
    ocp = _orbax()
    folder = _step_dir(directory, step)
    try:
        abstract = {  # what orbax stored: numpy arrays, raw key data for keys
            _leaf_name(i): jax.ShapeDtypeStruct(tuple(e["stored_shape"]), jnp.dtype(e["stored_dtype"]))
            for i, e in enumerate(entries)
            if e["stored"]
        }
    except (KeyError, TypeError) as err:
        raise _damaged(directory, step, f"{_MANIFEST} entry lacks a field ({err})") from None
    loaded: dict[str, Any] = {}
    if abstract:
        if not (folder / _STATE).is_dir():
            raise _damaged(directory, step, f"{_STATE}/ is missing")
        checkpointer = ocp.Checkpointer(ocp.StandardCheckpointHandler())
        try:
            loaded = checkpointer.restore(folder / _STATE, args=ocp.args.StandardRestore(abstract))
        except Exception as err:  # noqa: BLE001  truncated or garbled files fail in many ways inside orbax
            text = " ".join(str(err).split())
            raise _damaged(directory, step, f"{_STATE}/ unreadable ({type(err).__name__}: {text[:300]})") from None
        finally:
            checkpointer.close()
    values = []
    for i, entry in enumerate(entries):
        if entry["stored"]:
            if _leaf_name(i) not in loaded:
                raise _damaged(directory, step, f"{_STATE}/ lacks leaf {entry['path'] or '<root>'}")
            value = np.asarray(loaded[_leaf_name(i)])
        else:
            value = np.zeros(entry["stored_shape"], dtype=jnp.dtype(entry["stored_dtype"]))
        if list(value.shape) != list(entry["stored_shape"]) or str(value.dtype) != entry["stored_dtype"]:
            raise _damaged(
                directory, step, f"leaf {entry['path'] or '<root>'} came back as {value.dtype}{list(value.shape)}"
            )
        if verified and array_sha256(value) != entry.get("sha256"):
            raise _damaged(directory, step, f"leaf {entry['path'] or '<root>'} does not match its checksum")
        values.append(value)
    return values


def verify(directory: str | os.PathLike, step: int | None = None) -> dict:
    """Check one step (default: the latest) completely, arrays included, without a template;
    return its metadata. Raises CheckpointNotFoundError, or CheckpointCorruptError naming the
    damage (a format-1 step, which has no checksums, is refused as unverifiable)."""
    directory = pathlib.Path(directory).absolute()
    step = _resolve_step(directory, step)
    manifest, metadata, verified = _read_step_files(directory, step)
    if not verified:
        raise _damaged(directory, step, "format 1 has no checksums; it cannot be verified")
    _load_arrays(directory, step, manifest["leaves"], verified)
    return metadata


def intact_steps(directory: str | os.PathLike) -> list[int]:
    """Committed steps that pass `verify`, oldest first (reads every array: for tests and tools)."""
    out = []
    for step in all_steps(directory):
        try:
            verify(directory, step)
        except CheckpointCorruptError:
            continue
        out.append(step)
    return out


def _newest_first(directory: pathlib.Path, step: int | None, attempt, warn: bool = True):
    """`attempt(step)` for `step`, or (step None) for each committed step from the newest down
    until one is not damaged; damaged steps are reported on stderr (unless not `warn`). Raises
    CheckpointNotFoundError when there is no committed step, CheckpointCorruptError when every one
    is damaged."""
    if step is not None:
        return attempt(_resolve_step(directory, step))

    def warning(text: str) -> None:
        if warn:
            print(f"warning: {text}", file=sys.stderr, flush=True)

    steps = all_steps(directory)
    for newer in uncommitted_steps(directory):  # named, never passed over in silence
        if not steps or newer > steps[-1]:
            warning(
                f"checkpoint step {newer} in {directory} has no {_COMMITTED} marker (its save did not finish); skipped"
            )
    if not steps:
        raise CheckpointNotFoundError(f"no complete checkpoint in {directory}")
    damaged = []
    for candidate in reversed(steps):
        try:
            result = attempt(candidate)
        except CheckpointCorruptError as err:
            damaged.append(f"step {candidate}, {str(err).partition(' is damaged: ')[2]}")  # one line for all
            warning(f"{err}; skipped")
            continue
        if damaged:
            warning(f"using checkpoint step {candidate}, the newest intact one in {directory}")
        return result
    raise CheckpointCorruptError(f"no intact checkpoint in {directory}; every step is damaged: {'; '.join(damaged)}")


def read_metadata(directory: str | os.PathLike, step: int | None = None, warn: bool = True) -> dict:
    """The metadata saved with `step` (default: the latest whose files are intact), its checksum
    checked, without reading any arrays. `warn=False` leaves the steps it skips unnamed (for a
    look ahead of the `restore` that names them)."""
    directory = pathlib.Path(directory).absolute()
    return _newest_first(directory, step, lambda s: _read_step_files(directory, s)[1], warn)


def restore(directory: str | os.PathLike, template: PyTree, step: int | None = None) -> tuple[PyTree, dict]:
    """Load checkpoint `step` (default: the newest intact one) into the structure of `template`.

    `template` is a concrete or abstract (`jax.eval_shape`) pytree of the same structure, e.g. a
    freshly initialised state; its shapes and dtypes must match exactly (no silent casts, so the
    result is bit-identical to what was saved). Typed keys come back as typed keys of the saved impl.
    Every array is checked against the checksum saved with it. Without `step`, a damaged step is
    skipped with a warning on stderr naming it, and the next older one is tried.
    Returns (state, metadata). Raises CheckpointNotFoundError, CheckpointMismatchError, or
    CheckpointCorruptError (the requested step, or every step, is damaged).
    """
    directory = pathlib.Path(directory).absolute()
    paths, leaves, treedef = _flatten(template)

    def attempt(step: int):
        manifest, metadata, verified = _read_step_files(directory, step)
        if not verified:
            print(
                f"warning: checkpoint step {step} in {directory} is format 1 (no checksums); "
                "restored without verification",
                file=sys.stderr,
                flush=True,
            )
        entries = manifest["leaves"]
        _check_template(entries, paths, leaves, step)
        values = _load_arrays(directory, step, entries, verified)
        out = [_from_host(value, entry, leaf) for value, entry, leaf in zip(values, entries, leaves)]
        return jax.tree_util.tree_unflatten(treedef, out), metadata

    return _newest_first(directory, step, attempt)
