"""``periscope presets``: list the built-in setups."""

from __future__ import annotations

import argparse

from periscope.engine.model.setup import list_presets, load_setup


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "presets",
        help="list built-in setups",
        description="List the built-in setups accepted wherever --setup takes a file.",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    for name in list_presets():
        s = load_setup(name)
        print(
            f"{name}: wall {s.wall.shape[0]}x{s.wall.shape[1]} at D = {s.wall.distance} m, "
            f"scene {s.scene.shape[0]}x{s.scene.shape[1]}, L = {s.scene.subsamples**2}, "
            f"occluder {', '.join(p.kind for p in s.occluder.parts)}"
        )
    return 0
