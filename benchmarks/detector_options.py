"""Command-line options the benchmark scripts share (each runs as ``python benchmarks/NAME.py``,
which puts this folder on the import path)."""

from __future__ import annotations

import argparse


def add_reading_options(parser: argparse.ArgumentParser) -> None:
    """``--mirror-average`` (the default, as ``holocap capture``) / ``--single-reading``, into
    ``mirror_average``: the ``MediaPipeHolistic`` option the benchmark observes with."""
    parser.add_argument("--mirror-average", dest="mirror_average", action="store_true", default=True,
                        help="observe with MediaPipeHolistic(mirror_average=True), as holocap capture does (default)")
    parser.add_argument("--single-reading", dest="mirror_average", action="store_false",
                        help="observe with one reading per frame")
