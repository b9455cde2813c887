"""Shared pieces of the job subcommands (localize, reconstruct, run, demo)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

from tqdm import tqdm


def add_search_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the localization search."""
    parser.add_argument(
        "--no-polish",
        action="store_true",
        help="skip the model-fit refinement after the subspace search",
    )
    parser.add_argument(
        "--combine",
        choices=["mean", "median"],
        default="mean",
        help="how per-channel estimates are combined (default mean)",
    )


def progress_bar(desc: str) -> tuple[Callable[[str, float], None], Callable[[], None]]:
    """A tqdm bar fed by ``progress(stage, fraction)`` callbacks; returns (callback, close)."""
    bar = tqdm(
        total=100,
        desc=desc,
        unit="%",
        file=sys.stderr,
        leave=False,
        bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}",
    )
    from periscope.engine.stages import job_fraction

    def update(stage: str, fraction: float) -> None:
        value = 100 * job_fraction(stage, fraction)
        bar.set_description(f"{desc} [{stage}]")
        bar.n = max(bar.n, round(value, 1))
        bar.refresh()

    return update, bar.close
