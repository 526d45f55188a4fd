"""labflow: an asyncio lab-automation framework with a pluggy plugin architecture."""

from importlib.metadata import PackageNotFoundError, version

from labflow.hookspecs import hookimpl

try:
    __version__ = version("labflow")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0"

__all__ = ["__version__", "hookimpl"]
