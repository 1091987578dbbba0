"""Registers the pipeline's sub-commands on the CLI (kept apart so cli.py stays small)."""

from __future__ import annotations
