"""The command-line convention shared by every `python -m ecot_jax.<tool>`.

Each tool builds its parser with `make_parser`, which adds `--config FILE`, `--preset NAME`,
repeated `--set a.b.c=value` and `--out DIR`; `resolve_config` turns them into a `Config`
and prints it. `main_wrapper` turns the errors of `ecot_jax.errors` (`UserError` and its
kinds) and the operating system's refusals on a path into a one-line message and exit code 2
(no traceback; ECOT_DEBUG=1 shows it); any other exception is a bug and keeps its traceback.
This module only catches errors: library modules raise them from `ecot_jax.errors`.
"""

from __future__ import annotations

import argparse
import functools
import logging
import os
import sys
from typing import Callable, Optional

from ecot_jax.config import PRESETS, Config, load_config, preset_config
from ecot_jax.errors import UserError
from ecot_jax.workers import die_with_parent_if_asked

log = logging.getLogger("ecot_jax")


class _StderrHandler(logging.StreamHandler):
    """A StreamHandler on whatever `sys.stderr` is when a record is written, not the stream it
    was made with (a caller, pytest among them, may swap and close stderr)."""

    def __init__(self):
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):  # StreamHandler.__init__ / setStream assign it: always sys.stderr
        pass


def setup_logging(level: int = logging.INFO) -> None:
    """Timestamped logging to stderr (process 0 only in multi-process runs)."""
    root = logging.getLogger()
    if getattr(root, "_ecot_configured", False):
        return
    pid = os.environ.get("ECOT_PROCESS_ID") or os.environ.get("JAX_PROCESS_ID") or "0"
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname).1s %(name)s: %(message)s", "%H:%M:%S"))
    # a command's logging is ours alone: absl calls logging.basicConfig() the first time a
    # library logs through it (orbax does at import), which would print every line twice
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(level if pid == "0" else logging.WARNING)
    root._ecot_configured = True  # type: ignore[attr-defined]
    for noisy in ("absl", "jax._src", "orbax", "tensorflow"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


def make_parser(prog: str, description: str, default_out: Optional[str] = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description, epilog=config_keys_help(),
                                formatter_class=_HelpFormatter)
    p.add_argument("--config", metavar="FILE", default=None,
                   help="YAML config file (partial is fine: applied on top of its preset)")
    p.add_argument("--preset", default=None, choices=list(PRESETS),
                   help="named preset (default: the YAML's 'preset' key, else tiny)")
    p.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[],
                   help="override a config value, e.g. --set train.steps=100 (repeatable)")
    p.add_argument("--out", metavar="DIR", default=default_out, help="output directory")
    return p


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    pass


def config_keys_help() -> str:
    """Every config key with its default (the `tiny` preset), for --help."""

    def walk(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from walk(v, prefix + k + ".")
            else:
                yield f"  {prefix}{k}={v}"

    return "config keys for --set (defaults of the tiny preset):\n" + "\n".join(walk(preset_config("tiny").to_dict()))


def resolve_config(args: argparse.Namespace, extra_overrides: Optional[list[str]] = None,
                   echo: bool = True) -> Config:
    cfg = load_config(preset=args.preset, yaml_file=args.config,
                      overrides=list(extra_overrides or []) + list(args.overrides))
    if getattr(args, "out", None):
        cfg = cfg.replace(out=args.out)
    if echo:
        log.info("resolved config:\n%s", cfg.to_yaml().rstrip())
    return cfg


def enable_compilation_cache() -> None:
    """Keep compiled XLA programs across runs (MJX scenes take minutes to compile on a CPU).

    Uses $JAX_COMPILATION_CACHE_DIR when set, else $ECOT_CACHE/jit (default ~/.cache/ecot_jax/jit);
    ECOT_NO_JIT_CACHE=1 turns it off.
    """
    if os.environ.get("ECOT_NO_JIT_CACHE") == "1" or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    try:
        import jax

        root = os.path.expanduser(os.environ.get("ECOT_CACHE", "~/.cache/ecot_jax"))
        jax.config.update("jax_compilation_cache_dir", os.path.join(root, "jit"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    except Exception as e:  # an old jax without the option: run uncached
        log.debug("no compilation cache: %s", e)


def die(msg: str, code: int = 2) -> None:
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(code)


def user_message(e: BaseException) -> Optional[str]:
    """The one-line message for an error caused by the user's files, else None (a bug): the
    operating system's refusals on a path (no such file, not a directory, is a directory,
    exists, permission denied). `errors.UserError` and its kinds are caught before this."""
    if isinstance(e, (FileNotFoundError, NotADirectoryError, IsADirectoryError, FileExistsError, PermissionError)):
        return f"{e.filename}: {e.strerror.lower()}" if e.filename is not None and e.strerror else str(e)
    return None


def main_wrapper(fn: Callable[[Optional[list[str]]], int | None]) -> Callable[[Optional[list[str]]], int]:
    """Run a CLI main: user errors -> one line + exit 2; bugs keep their traceback."""

    @functools.wraps(fn)
    def wrapped(argv: Optional[list[str]] = None) -> int:
        die_with_parent_if_asked()
        setup_logging()
        enable_compilation_cache()
        try:
            rc = fn(argv)
        except UserError as e:  # errors.ConfigError, DatasetError and LayoutError are UserErrors
            print(f"error: {e}", file=sys.stderr)
            return 2
        except Exception as e:  # a bad dataset or path given by the user: one line, no traceback
            msg = user_message(e)
            if msg is None or os.environ.get("ECOT_DEBUG") == "1":
                raise
            print(f"error: {msg}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            return 130
        return int(rc or 0)

    return wrapped
