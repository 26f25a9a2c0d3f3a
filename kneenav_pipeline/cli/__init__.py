"""The ``kneenav`` command (``kneenav_pipeline.cli:main``)."""

from .main import build_parser, main

__all__ = ["build_parser", "main"]
