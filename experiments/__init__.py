"""Command-line faces of qttdm-jax: training, evaluation, benchmarks, description and plots.

Importing this package (as `python -m experiments.<command>` does) silences three harmless
start-up messages of our dependencies, each matched exactly at its source: MJX's "Failed to import
warp", MuJoCo's absl warning about cheetah.xml's `settotalmass`, and glfw's "DISPLAY is missing"
(dm_control falls back to EGL/OSMesa). The filters hook the imports of `mujoco.mjx.warp` and
`absl.logging`, so nothing is imported here.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import importlib.abc
import importlib.machinery
import io
import logging
import os
import re
import sys
import tempfile
import warnings
from pathlib import Path
from typing import NoReturn

from qttdm_jax.checks import parse_int

_WARP_MODULE = "mujoco.mjx.warp"
_WARP_MISSING = re.compile(r"^Failed to import (warp|mujoco_warp): No module named 'warp'$")
_SETTOTALMASS = "compiler attribute 'settotalmass' is deprecated"
_GLFW_NO_DISPLAY = r"\(65550\) b'X11: The DISPLAY environment variable is missing'"


def fail(msg) -> int:
    """Print `error: msg` on stderr; returns 2, a command's exit status for a clean error."""
    print(f"error: {msg}", file=sys.stderr)
    return 2


def int_in(least: int | None, most: int | None = None, *, many: bool = False):
    """An argparse type: an integer from `least` to `most` (no bound where None; an upper one
    comes with a lower), written as `checks.parse_int` reads it (5e5 and 500k too), or with
    `many` comma-separated ones, e.g. 1,64,1024."""
    accepted = "integers" + (f" {least} to {most}" if most is not None
                             else f" >= {least}" if least is not None else "")
    accepted += (", comma-separated" if many else "") + " (5e5 and 500k read as 500000)"

    def parse(text: str):
        try:
            values = [parse_int(v) for v in text.split(",")]
        except ValueError:
            values = []
        if not values or (len(values) > 1 and not many) or not all(
                (least is None or least <= v) and (most is None or v <= most) for v in values):
            raise argparse.ArgumentTypeError(f"invalid value {text!r}: accepted values are "
                                             + accepted)
        return values if many else values[0]
    return parse


positive_int = int_in(1)
positive_ints = int_in(1, many=True)
integer = int_in(None)


def steps_label(x: float, _pos=None) -> str:
    """Env steps as the paper and parse_int write them: 500000 -> 500K, 1e6 -> 1M, 1500 -> 1.5K
    (`_pos`: so that it is a matplotlib tick formatter as it stands)."""
    for scale, suffix in ((1e6, "M"), (1e3, "K")):
        if abs(x) >= scale:
            return f"{x / scale:g}{suffix}"
    return f"{x:g}"


def names_of(*accepted: str):
    """An argparse type: comma-separated names, each one of `accepted`."""
    def names(text: str) -> list[str]:
        values = text.split(",")
        if not set(values) <= set(accepted):
            raise argparse.ArgumentTypeError(f"invalid value {text!r}: accepted values are "
                                             + ", ".join(accepted))
        return values
    return names


@contextlib.contextmanager
def replacing(path: Path):
    """A temporary path beside `path` to write to: it replaces `path` when the block ends without
    an error, so that `path` holds either its old content or the whole new one; else it is
    deleted."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def check_writable(folder, what: str) -> None:
    """Create `folder` if missing and write a file in it; ValueError `cannot write {what}: ...`
    when either fails."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".write-test-"):
            pass
    except OSError as e:
        # a file where a folder should be: mkdir says only "File exists" or "Not a directory"
        blocking = next((f for f in (folder, *folder.parents) if f.exists() and not f.is_dir()),
                        None)
        why = f"{blocking} is a file, not a folder" if blocking else e.strerror or e
        raise ValueError(f"cannot write {what}: {why}") from None


def set_keys(assignments) -> list[str]:
    """The field of each --set "section.key=value" entry, once each, in order."""
    return list(dict.fromkeys(a.partition("=")[0].strip() for a in assignments))


def lock_out(out: Path) -> int:
    """A descriptor holding an exclusive lock on the --out directory `out` (created if missing)
    of a train or a study until it is closed: two processes writing one run would interleave
    its logs and checkpoints. ValueError if another process holds it."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a directory: give a directory path")
    check_writable(out, f"to --out {out}")
    fd = os.open(out, os.O_RDONLY)
    held = _flock(fd, fcntl.LOCK_EX)
    if held is False:
        os.close(fd)
        raise ValueError(f"--out {out} is in use: another train (or study) process is writing "
                         "into it; let it finish or stop it first (it checkpoints on Ctrl-C), "
                         "or give another --out")
    if held is None:  # some network mounts: run unguarded
        inform(f"warning: cannot lock --out {out} (its file system has no flock): a second "
               "train or study writing into it would not be refused")
    return fd


def _flock(fd: int, kind: int) -> bool | None:
    """Takes a `kind` lock on `fd` without waiting: True if taken, False if another process
    holds a lock that excludes it, None on a file system without flock."""
    try:
        fcntl.flock(fd, kind | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    except OSError:
        return None


def as_flag(message: str, args) -> str:
    """A config error about a field the user gave as a flag names the flag typed."""
    for flag, key in (("--env-steps", "train.env_steps"), ("--envs-per-seed",
                                                           "train.envs_per_seed")):
        if getattr(args, flag[2:].replace("-", "_"), None) is not None:
            message = re.sub(rf"^invalid {re.escape(key)}=([^:\s]+)", rf"invalid {flag}=\1 ({key})",
                             message)
    return message


def in_use(out: Path) -> bool:
    """Whether a train or study holds `out`'s lock now (never, where flock is missing)."""
    try:
        fd = os.open(out, os.O_RDONLY)
    except OSError:
        return False
    try:
        return _flock(fd, fcntl.LOCK_SH) is False
    finally:
        os.close(fd)


class OutLock:
    """`lock_out` taken in two steps: `early()` on a directory that exists, so that a run in
    progress is named before its files are judged, and `take()` once the request is checked,
    so that a refused request makes no directory. `close()` releases it (once)."""

    def __init__(self, out: Path):
        self.out, self.fd = out, None

    def early(self) -> None:
        if self.out.is_dir():
            self.take()

    def take(self) -> None:
        if self.fd is None:
            self.fd = lock_out(self.out)

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def check_output(path, flag: str, *, image: bool = False) -> None:
    """Before any work: the file an output flag names is not a directory, is of a type matplotlib
    writes (if `image`), and its folder is writable (created if missing); else ValueError naming
    `flag`."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{flag} {path} is a directory: give a file path")
    if image:
        from matplotlib.figure import Figure

        supported = Figure().canvas.get_supported_filetypes()
        if path.suffix.lower().lstrip(".") not in supported:
            raise ValueError(f"invalid {flag} {path}: accepted file types are "
                             f"{', '.join('.' + k for k in sorted(supported))}")
    check_writable(path.absolute().parent, f"{flag} {path}")


def run_main(main) -> NoReturn:
    """Exit with `main()`'s status. A reader that closes the pipe early (`| head`) ends the
    command quietly with a shell's SIGPIPE status, 141, as `cat` would, not with a traceback;
    Ctrl-C that the command does not handle itself ends it with one line and status 130."""
    try:
        status = main()
        sys.stdout.flush()  # here, not at exit, where a closed pipe can no longer be caught
    except KeyboardInterrupt:
        inform("interrupted")
        status = 130
    except BrokenPipeError:
        # stdout's buffer still holds what did not fit: give it somewhere to go at exit
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        status = 141
    sys.exit(status)


class Parser(argparse.ArgumentParser):
    """argparse whose refusals are one line, as every other check's: `error: ...` and where
    --help is, status 2 (argparse's own prints the usage block first)."""

    def error(self, message: str) -> NoReturn:
        inform(f"error: {message} ({self.prog} --help lists the flags)")
        sys.exit(2)


def inform(msg: str) -> None:
    """A progress or warning line on stderr, flushed at once."""
    print(msg, file=sys.stderr, flush=True)


def _drop_settotalmass(record: logging.LogRecord) -> bool:
    """A logging filter: drops MuJoCo's deprecation warning for dm_control's `settotalmass`."""
    return not (record.levelno == logging.WARNING and str(record.msg).startswith(_SETTOTALMASS))


def _filter_absl() -> None:
    logger = logging.getLogger("absl")  # absl.logging has made it an ABSLLogger by now
    if _drop_settotalmass not in logger.filters:
        logger.addFilter(_drop_settotalmass)


def _run_warp_quietly(exec_module):
    def run(module):
        buf = io.StringIO()
        try:
            with contextlib.redirect_stdout(buf):
                exec_module(module)
        finally:
            kept = [ln for ln in buf.getvalue().splitlines(keepends=True)
                    if not _WARP_MISSING.match(ln.rstrip("\n"))]
            sys.stdout.write("".join(kept))
    return run


def _after_absl(exec_module):
    def run(module):
        exec_module(module)
        _filter_absl()
    return run


class _ImportHooks(importlib.abc.MetaPathFinder):
    """Wraps the normal loading of two modules; finds nothing itself (every other import, and
    these two when the path finder cannot find them, goes on as if it were not here)."""

    _wrappers = {_WARP_MODULE: _run_warp_quietly, "absl.logging": _after_absl}

    def find_spec(self, fullname, path, target=None):
        wrap = self._wrappers.get(fullname)
        if wrap is None:
            return None
        spec = importlib.machinery.PathFinder.find_spec(fullname, path, target)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        spec.loader.exec_module = wrap(spec.loader.exec_module)  # this spec's loader only
        return spec


def _install() -> None:
    warnings.filterwarnings("ignore", message=_GLFW_NO_DISPLAY, module=r"glfw\Z")
    if "absl.logging" in sys.modules:
        _filter_absl()
    if not any(isinstance(f, _ImportHooks) for f in sys.meta_path):
        sys.meta_path.insert(0, _ImportHooks())


_install()
