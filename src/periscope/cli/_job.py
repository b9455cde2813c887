"""Shared pieces of the job subcommands (localize, reconstruct, run, demo)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

if TYPE_CHECKING:
    from periscope.engine.localize import SearchSchedule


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


def schedule_from_args(args: argparse.Namespace) -> SearchSchedule:
    """The search of ``--no-polish`` and ``--combine`` (the defaults where absent)."""
    from periscope.engine.localize import SearchSchedule, SubspaceConfig

    schedule = SearchSchedule(subspace=SubspaceConfig(combine=getattr(args, "combine", "mean")))
    return schedule.subspace_only() if getattr(args, "no_polish", False) else schedule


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
    from periscope.engine.progress import job_fraction

    def update(stage: str, fraction: float) -> None:
        value = 100 * job_fraction(stage, fraction)
        bar.set_description(f"{desc} [{stage}]")
        bar.n = max(bar.n, round(value, 1))
        bar.refresh()

    return update, bar.close


def warn_if_untrusted(command: str, uncertainty: Mapping[str, Any] | None) -> None:
    """One line on stderr when the position's uncertainty exceeds the patch's shadow.

    ``uncertainty`` is ``result.json``'s section of that name; the exit
    status does not change.
    """
    warning = (uncertainty or {}).get("warning")
    if warning:
        print(f"periscope {command}: warning: {warning}", file=sys.stderr)
