"""The TOML reader: the standard library's ``tomllib`` from Python 3.11, ``tomli`` (the same parser) before.

The one place the fallback is written; configurations, parameter files and ``models.toml`` all read through
it (``build_hooks/bundled.py`` runs before the package exists and has its own two lines)."""
try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

loads = tomllib.loads
TOMLDecodeError = tomllib.TOMLDecodeError

__all__ = ["TOMLDecodeError", "loads", "tomllib"]
