"""JAX persistent compilation cache shared by the CLI, the benchmarks and the tests.

Compiling one MJX step of the robot takes 30-65 s on a small CPU; the cache makes every later
process that compiles the same program load it from disk instead.
"""

from __future__ import annotations

import os
import pathlib

DEFAULT_DIR = pathlib.Path(os.environ.get("IPK_JAX_CACHE", pathlib.Path.home() / ".cache" / "ipk_jax" / "xla"))


def _jaxlib_version() -> tuple[int, int]:
    from importlib.metadata import version

    major, minor = version("jaxlib").split(".")[:2]
    return int(major), int(minor)


def configure_xla_flags(fast_compile: bool | None = None, robot: bool = False) -> None:
    """Set XLA CPU flags before jax initialises its backend.

    The fusion emitters of XLA:CPU compile the MJX step far more slowly (and batched MJX
    programs sometimes not in minutes); the classic emitters are used instead. `fast_compile`
    also turns LLVM's optimisations off: the env step then compiles in about 60% of the time and
    runs about 10% slower, the better trade for tests. Not for training runs: a SAC run on the
    CPU compiled this way went NaN within its first 400 updates where the same run compiled
    normally learned (`IPK_JAX_FAST_COMPILE=1 python experiments/compare.py --variants sac
    --epochs 1 --seeds 1 --prior experiments/results/prior.json --out /tmp/x`). None reads the
    environment variable IPK_JAX_FAST_COMPILE (1 to turn it on).

    `robot`: a process that drives the robot (`train real`); see `configure_robot_dispatch`.
    """
    if robot:
        configure_robot_dispatch()
    if fast_compile is None:
        fast_compile = os.environ.get("IPK_JAX_FAST_COMPILE", "0") == "1"
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in flags and _jaxlib_version() < (0, 11):  # flag gone in 0.11
        flags += " --xla_cpu_use_fusion_emitters=false"
    if fast_compile and "xla_backend_optimization_level" not in flags:
        flags += " --xla_backend_optimization_level=0"
    os.environ["XLA_FLAGS"] = flags.strip()


def configure_robot_dispatch() -> None:
    """Synchronous CPU dispatch, for the robot's actor/learner split (docs/realtime.md): each jitted
    program then runs on the thread that calls it, so the learner thread's lower priority reaches
    its programs and the actor's `act` runs on the control loop's own thread, instead of both
    queuing on JAX's dispatch threads at normal priority. Only before JAX's backend starts (the
    client is made with it); afterwards it is left as it is, so that the setting still says what the
    client does (a test process that calls `train real`'s main after other tests)."""
    import jax

    try:
        from jax._src.xla_bridge import backends_are_initialized
    except ImportError:  # moved in another JAX: set it regardless

        def backends_are_initialized() -> bool:
            return False

    if not backends_are_initialized():
        jax.config.update("jax_cpu_enable_async_dispatch", False)


def named(path: pathlib.Path) -> str:
    """How the messages name the cache directory `path`: by the variable where it set it."""
    given = os.environ.get("IPK_JAX_CACHE")
    return f"IPK_JAX_CACHE={path}" if given and pathlib.Path(given) == path else f"the compile cache {path}"


def others_can_write(path: pathlib.Path) -> str | None:
    """Why users other than this one could write the directory `path` (then whatever they put in
    it would run in every process that reads it: XLA's compiled programs are machine code), or
    None. A group that is the user's own (a user private group) counts as the user's."""
    import grp
    import pwd
    import stat

    st = path.stat()
    if st.st_uid != os.getuid():
        return f"it belongs to another user (uid {st.st_uid})"
    if st.st_mode & stat.S_IWOTH:
        return f"every user may write it (mode {stat.S_IMODE(st.st_mode):o})"
    if st.st_mode & stat.S_IWGRP:
        user = pwd.getpwuid(os.getuid()).pw_name
        try:
            group = grp.getgrgid(st.st_gid)
        except KeyError:
            return f"its group (gid {st.st_gid}) may write it"
        if group.gr_name != user or set(group.gr_mem) - {user}:
            return f"group {group.gr_name} may write it (mode {stat.S_IMODE(st.st_mode):o})"
    return None


def checked_dir(path: pathlib.Path) -> pathlib.Path:
    """`path` made (only this user may write a folder made here) and checked: `UserError` naming
    it (`named`) where it is not a directory or others could write it."""
    from ipk_jax.exits import UserError

    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
    except FileExistsError:
        raise UserError(f"{named(path)}: not a directory; point IPK_JAX_CACHE at a directory (or unset it)") from None
    except OSError as err:
        raise UserError(f"{named(path)}: cannot be made ({err.strerror}); point IPK_JAX_CACHE elsewhere") from None
    problem = others_can_write(path)
    if problem:
        raise UserError(
            f"{named(path)}: {problem}, and the compiled programs read from it run in this process; "
            f"use a directory only you can write (chmod go-w {path}, or another IPK_JAX_CACHE)"
        )
    return path


def enable(cache_dir: str | os.PathLike | None = None, fast_compile: bool | None = None) -> pathlib.Path:
    """Turn on the persistent compilation cache (idempotent) and return its directory, refused
    (`checked_dir`: `ipk_jax.exits.UserError`) where it is not a directory only this user can write.

    `fast_compile=None` reads the environment variable IPK_JAX_FAST_COMPILE (1 to turn it on).
    """
    path = checked_dir(pathlib.Path(cache_dir or DEFAULT_DIR))
    configure_xla_flags(fast_compile)
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
