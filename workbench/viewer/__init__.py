"""The browser workbench (viser): a thin layer over the same API the CLI uses."""

from .app import Workbench, serve

__all__ = ["Workbench", "serve"]
