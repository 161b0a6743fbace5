"""The one command-line path for configs: ``--config FILE`` and ``--config.a.b=value`` through
``ml_collections.config_flags`` on a locked config, shared by every command that takes one.

Commands parse their own options with ``argparse`` from what :func:`parse_config_args` leaves;
the config part is always parsed here, so every command reads files, overrides, tuples and
booleans the same way, and an unknown key is one error naming it.
"""

from __future__ import annotations

import difflib
from collections.abc import Sequence
from pathlib import Path

import ml_collections
from absl import flags
from ml_collections import config_flags

from sfs_jax import config as config_lib
from sfs_jax import workdir_config

# The schema module defines ``get_config()``: it is the default config file.
DEFAULT_CONFIG_FILE = str(Path(config_lib.__file__).resolve())


class ConfigArgError(ValueError):
    """A ``--config`` file or override could not be used (the message names it)."""


def split_config_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """Separate ``--config FILE`` / ``--config.a.b=v`` / ``--config.a.b v`` from the rest."""
    config_args, rest = [], []
    args = list(argv)
    i = 0
    while i < len(args):
        arg = args[i]
        key = arg.split("=", 1)[0]
        if key == "--config" or key.startswith("--config."):
            config_args.append(arg)
            if "=" not in arg:
                if i + 1 >= len(args):
                    raise ConfigArgError(f"{arg} needs a value")
                config_args.append(args[i + 1])
                i += 1
        else:
            rest.append(arg)
        i += 1
    return config_args, rest


def _unknown_key_message(config: ml_collections.ConfigDict, override: str) -> str:
    """``unknown config key 'train.lrr' (did you mean 'train.lr'?)``."""
    flat = config_lib.flatten(config.to_dict())
    close = difflib.get_close_matches(override, list(flat), n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    return f"unknown config key '{override}'{hint}"


def _override_keys(config_args: Sequence[str]) -> list[str]:
    keys = []
    for arg in config_args:
        key = arg.split("=", 1)[0]
        if key.startswith("--config."):
            keys.append(key[len("--config."):])
    return keys


def load_config(config_args: Sequence[str], default_file: str | None = None
                ) -> tuple[ml_collections.ConfigDict, str | None]:
    """Parse ``--config`` arguments into a checked config; returns it and the file it came from
    (``None`` for the built-in default).

    Each call uses a fresh ``FlagValues``, so commands can be called in-process repeatedly (tests,
    notebooks) without absl's global flag state.
    """
    config_args = list(config_args)
    file_arg = next((a for a in config_args if a.split("=", 1)[0] == "--config"), None)
    path = None
    if file_arg is not None:
        path = (file_arg.split("=", 1)[1] if "=" in file_arg
                else config_args[config_args.index(file_arg) + 1])
        if not Path(path.split(":", 1)[0]).is_file():
            raise ConfigArgError(f"config file not found: {path}")
        if path.lower().endswith(".json"):  # a stored config: read as JSON, not run as Python
            _check_json_config(path)
            config_args = _with_file(config_args, f"{workdir_config.FILE}:{path}")
    argv = ["sfs_jax", *config_args]
    fv = flags.FlagValues()
    try:
        # The default file is loaded (and the overrides typed) already while defining the flag.
        config_flags.DEFINE_config_file("config", default_file or DEFAULT_CONFIG_FILE,
                                        "config file (get_config())", flag_values=fv,
                                        lock_config=True, sys_argv=argv)
        fv(argv)
        config = fv.config
    except (flags.Error, AttributeError, KeyError, TypeError, ValueError, OSError,
            SyntaxError, NameError) as e:
        raise ConfigArgError(_describe(e, config_args)) from None
    if not isinstance(config, ml_collections.ConfigDict):
        raise ConfigArgError(f"config file {path} must return a ConfigDict from get_config()")
    try:
        config_lib.check_keys(config)
    except KeyError as e:
        raise ConfigArgError(f"config file {path}: {e.args[0]}") from None
    return config, path


def _check_json_config(path: str) -> None:
    """A JSON config that cannot be used is one error naming the file (config_flags would only
    say that parsing failed)."""
    try:
        workdir_config.get_config(path)
    except (OSError, KeyError, TypeError, ValueError) as e:
        raise ConfigArgError(str(e.args[0]) if e.args else str(e)) from None


def _with_file(config_args: Sequence[str], path: str) -> list[str]:
    """``config_args`` with the ``--config FILE`` argument replaced by ``--config=path``."""
    out, skip = [], False
    for i, arg in enumerate(config_args):
        if skip:
            skip = False
            continue
        if arg.split("=", 1)[0] == "--config":
            out.append(f"--config={path}")
            skip = "=" not in arg and i + 1 < len(config_args)
        else:
            out.append(arg)
    return out


def _describe(error: BaseException, config_args: Sequence[str]) -> str:
    """One line for whatever absl / config_flags raised."""
    text = str(error.args[0]) if error.args else type(error).__name__
    if isinstance(error, AttributeError | KeyError) or "does not exist" in text:
        try:
            schema = config_lib.base_config()
            for key in _override_keys(config_args):
                parts = key.split(".")
                node = schema
                for part in parts:
                    if not isinstance(node, ml_collections.ConfigDict) or part not in node:
                        return _unknown_key_message(schema, key)
                    node = node[part]
        except Exception:  # noqa: BLE001 - fall back to absl's own words
            pass
    return text.strip().splitlines()[0] if text.strip() else type(error).__name__


def parse_config_args(argv: Sequence[str], default_file: str | None = None
                      ) -> tuple[ml_collections.ConfigDict, str | None, list[str]]:
    """``(config, config_file, remaining_argv)`` for a command's ``argv``."""
    config_args, rest = split_config_args(argv)
    config, path = load_config(config_args, default_file)
    return config, path, rest
