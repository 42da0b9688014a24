"""Fetch the robosuite meshes and textures used by synthetic scenes into the saaf cache.

Runs ``pip download robosuite==<version> --no-deps`` (robosuite is not installed) and extracts only the
object meshes and material photos that ``saaf synth`` uses. Without them, synthetic scenes use
procedural stand-ins for those objects. Usage: ``python scripts/fetch_assets.py [--cache DIR]``.
"""

from __future__ import annotations

import argparse
import sys

from saaf.errors import SaafError
from saaf.scene.synth.assets import ROBOSUITE_VERSION, fetch_assets


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", default=None, help="cache folder (default $SAAF_CACHE or ~/.cache/saaf)")
    args = parser.parse_args()
    try:
        path = fetch_assets(args.cache, quiet=True)
    except SaafError as e:
        print(f"fetch_assets: {e}", file=sys.stderr)
        return 1
    print(f"robosuite {ROBOSUITE_VERSION} assets in {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
