"""The user-facing errors: one base, :class:`MarlrefineError`, that the CLI catches once and
prints as one line (``marlrefine: error: ...``, exit 2). Each message names the problem and the fix.

The subclasses say which part refused the input. They are defined here, in a module that imports
nothing else from marlrefine, so that every layer can raise them (the modules they belong to
re-export them under the names they have always had). Each also derives from the builtin a
caller would expect (``ValueError``, or ``RuntimeError`` for the execution backend).
"""


class MarlrefineError(Exception):
    """Bad input or a refused request, explained in one line."""


class ConfigError(MarlrefineError, ValueError):
    """A config file, command-line flag or argument that cannot be used as written."""


class SpecError(MarlrefineError, ValueError):
    """A spec formula that does not parse, or names a signal or scope the env does not have."""


class EnvError(MarlrefineError, ValueError):
    """An env that cannot be built or does not keep the VecEnv contract."""


class CheckpointError(MarlrefineError, ValueError):
    """A checkpoint directory that is missing, damaged or of another architecture."""


class StoreError(MarlrefineError, ValueError):
    """An evaluation store (``falsify/<spec>.jsonl``, ``certify/rollouts.jsonl``) that cannot be used."""


class RunDirError(MarlrefineError, ValueError):
    """A run directory that cannot be used as asked (locked, stale, not writable, a bad name)."""


class ParallelError(MarlrefineError, RuntimeError):
    """The execution backend (Ray) could not be started or reached."""
