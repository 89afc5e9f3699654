"""The user-facing error of a config that cannot be used as written (one line, names the fix).

Kept apart from :mod:`marlrefine.config` so that the builders the config validates with
(:mod:`marlrefine.builders`) can raise it without importing the config back.
"""


class ConfigError(ValueError):
    """A config file that cannot be used as written."""
