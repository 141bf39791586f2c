"""``groundret synth OUT --preset {tiny,demo,microgps,warehouse}``: write a synthetic dataset."""
from __future__ import annotations

import argparse
import sys
import time

from groundret.data.synth.presets import PRESET_NAMES
from groundret.data.synth.textures import FAMILIES

# what a rerun does after Ctrl-C (groundret.cli.interrupted_message)
ON_INTERRUPT = "rerun the same command to finish: the images already written are kept"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Generate procedural ground-texture worlds in the Micro-GPS layout: per texture a\n"
        "lawn-mower reference map (database.txt), query sequences along smooth robot paths\n"
        "(normal, otherday, night, occlusion, blur), calibration.json and splits.json.\n"
        "Same seed, same bytes.")
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (
        "presets:\n"
        "  tiny       160x120, all six textures, 16 references, 30 train + 16 test images each (tests; seconds)\n"
        "  demo       320x240, 2.5 m^2 and 225 references per texture, 300 train, 120 test (< 2 min)\n"
        "  microgps   640x480 (--resolution 1288x964 for the real size), 12.75-41.76 m^2 and\n"
        "             2,014-4,043 references per texture, 500-image test sequence + condition tests\n"
        "  warehouse  160x120, concrete, 1,000 m^2 (~41,000 references), streamed to disk\n")
    parser.add_argument("out", metavar="OUT", help="output dataset folder (created; texture folders inside)")
    parser.add_argument("--preset", choices=PRESET_NAMES, default="demo", help="what to generate (default: demo)")
    parser.add_argument("--textures", metavar="A,B,...", default=None,
                        help="comma-separated subset of: " + ", ".join(FAMILIES) + " (default: the preset's)")
    parser.add_argument("--seed", type=int, default=0, help="world and path seed (default: 0)")
    parser.add_argument("--resolution", metavar="WxH", default=None,
                        help="image size in pixels; the footprint is always 200 mm wide (mm_per_px = 200 / W)")
    parser.add_argument("--area-m2", type=float, default=None, dest="area_m2",
                        help="mapped area per texture in m^2 (keeps the preset's reference density)")
    parser.add_argument("--jobs", type=int, default=None, help="worker processes (default: the preset's, 1 or 2)")


def run(args: argparse.Namespace) -> int:
    from groundret.data.synth.generate import generate

    # Ctrl-C or SIGTERM (groundret.cli) stops the workers; a rerun keeps the whole images.
    start = time.perf_counter()
    out = generate(args.out, preset=args.preset, textures=args.textures, seed=args.seed,
                   resolution=args.resolution, area_m2=args.area_m2, jobs=args.jobs)
    print(f"synth: wrote {args.preset} dataset to {out} in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return 0
