"""The errors a user's input can cause: the ground floor, imported by every module that refuses
bad input; the command line (`cli.main_wrapper`) prints any of them as one line and exits 2.

    UserError       bad input of any kind (a path, an argument, a run that does not match)
    ConfigError     a config value, key or file (config, --set, a preset or suite name)
    DatasetError    a dataset directory that cannot be read: incomplete, damaged, another format
    LayoutError     a sample that cannot be laid out under the recipe's settings (recipe.max_len)
    RunError        a training run's directory that cannot be used: damaged assets or checkpoints

The last four are also ValueErrors, so library callers may catch them as such.
"""

from __future__ import annotations


class UserError(Exception):
    """Bad input from the user: printed as one line, exit code 2."""


class ConfigError(UserError, ValueError):
    """A user error in a config file or override (exit code 2 at the command line)."""


class DatasetError(UserError, ValueError):
    """A dataset directory that cannot be read: incomplete, damaged or of another format."""


class LayoutError(UserError, ValueError):
    """A sample cannot be laid out under the recipe's settings (recipe.max_len too short)."""


class RunError(UserError, ValueError):
    """A training run's directory (its assets/ or checkpoints/) that cannot be used: a file that is
    garbled or of the wrong structure, or no checkpoint step that can be restored."""
