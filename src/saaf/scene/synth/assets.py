"""Mesh and texture assets: pybullet_data (installed with pybullet) and robosuite's wheel (downloaded).

robosuite ships textured object meshes (cans, lemon, bread, cereal box, milk carton) and material photos
under the MIT licence. Installing robosuite would pull MuJoCo and much more, so ``fetch_assets`` runs
``pip download robosuite==ROBOSUITE_VERSION --no-deps`` into the cache and extracts only the files listed
in ``ROBOSUITE_FILES``; the wheel itself is deleted afterwards.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

from saaf.errors import SaafError
from saaf.io import cache_root

ROBOSUITE_VERSION = "1.5.2"
_PREFIX = "robosuite/models/assets/"
ROBOSUITE_MESHES = ["can", "lemon", "bread", "cereal", "milk", "bottle"]
ROBOSUITE_TEXTURES = [
    "soda.png",
    "can.png",
    "lemon.png",
    "bread.png",
    "cereal.png",
    "ceramic.png",
    "glass.png",
    "light-wood.png",
    "light-gray-floor-tile.png",
    "cream-plaster.png",
    "gray-plaster.png",
]
ROBOSUITE_FILES = [f"objects/meshes/{m}.obj" for m in ROBOSUITE_MESHES] + [
    f"textures/{t}" for t in ROBOSUITE_TEXTURES
]


def asset_dir(cache: str | Path | None = None) -> Path:
    """Folder that holds the extracted robosuite files (``<cache>/assets/robosuite-<version>``)."""
    root = Path(cache).expanduser() if cache is not None else cache_root()
    return root / "assets" / f"robosuite-{ROBOSUITE_VERSION}"


def robosuite_assets(cache: str | Path | None = None) -> Path | None:
    """The asset folder when every needed file is present, else None."""
    d = asset_dir(cache)
    return d if all((d / f).is_file() for f in ROBOSUITE_FILES) else None


def pybullet_data_dir() -> Path:
    """pybullet_data's folder (duck, soccer ball, mug, ...)."""
    import pybullet_data

    return Path(pybullet_data.getDataPath())


def extract_wheel(wheel: str | Path, dest: str | Path) -> list[Path]:
    """Extract ``ROBOSUITE_FILES`` from a robosuite wheel into ``dest`` (atomically per file)."""
    dest = Path(dest)
    out = []
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        missing = [f for f in ROBOSUITE_FILES if _PREFIX + f not in names]
        if missing:
            raise SaafError(wheel, f"robosuite wheel lacks {', '.join(missing)}")
        for f in ROBOSUITE_FILES:
            target = dest / f
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = target.with_name(f".{target.name}.tmp")
            with z.open(_PREFIX + f) as src, open(tmp, "wb") as dst:
                shutil.copyfileobj(src, dst)
            os.replace(tmp, target)
            out.append(target)
    return out


def fetch_assets(cache: str | Path | None = None, quiet: bool = False) -> Path:
    """Download robosuite's wheel (no dependencies, not installed) and extract the needed assets.

    Returns the asset folder. Does nothing when the assets are already there. Raises ``SaafError`` when
    pip cannot download the wheel (e.g. no network).
    """
    found = robosuite_assets(cache)
    if found is not None:
        return found
    dest = asset_dir(cache)
    with tempfile.TemporaryDirectory(prefix="saaf-robosuite-") as tmp:
        cmd = [
            sys.executable,
            "-m",
            "pip",
            "download",
            f"robosuite=={ROBOSUITE_VERSION}",
            "--no-deps",
            "--only-binary=:all:",
            "-d",
            tmp,
        ]
        if quiet:
            cmd.append("-q")
        proc = subprocess.run(cmd, capture_output=quiet, text=True)
        wheels = list(Path(tmp).glob("robosuite-*.whl"))
        if proc.returncode != 0 or not wheels:
            detail = (proc.stderr or "").strip().splitlines()[-1:] if quiet else []
            raise SaafError(
                f"robosuite=={ROBOSUITE_VERSION}",
                "pip download failed"
                + (f": {detail[0]}" if detail else "")
                + "; synthetic scenes will use procedural stand-ins for its objects",
            )
        extract_wheel(wheels[0], dest)
    return dest
