"""Regenerate the synthetic scenes in datasets/ (fixed seeds): ``python datasets/make_datasets.py [OUT]``.

three_blocks: the paper's figure 5 (Algorithm 1; labels background, south, north, east).
facade: figure 6 / Table I (an oblique, non-rectified view; more wrong paint).
house, silo, mug: the other shipped grammars (pyramids, cylinders, domes, a turned half-cylinder).
mug_views: the mug seen from three sides 120° apart, from a little above (a multi-view scene:
one θg, three cameras, the whole mug in each). The first sees the handle's thickness nearly
face-on, the second its outline from behind, the third hardly any of it.
facade_pair: the facade seen obliquely from its right and from its left.

The simulated painting splashes wrong paint (blobs, both added and removed) but does not shift or
erode a label's region: a systematic misregistration moves the energy's minimum away from the
truth (a 1-pixel shift of a 29-pixel band is a 3 % error), and the benchmark suite measures the
searcher, not that bias. ``workbench synth --shift/--morph`` makes the biased kind.
"""

import math
import sys
from pathlib import Path

from workbench.synth import Noise, synthesize

HERE = Path(__file__).resolve().parent
GRAMMARS = HERE.parent / "grammars"

SCENES = {
    "three_blocks": dict(
        grammar=GRAMMARS / "building_mass.psml",
        truth={"building.width": 10, "building.height": 6, "building.depth": 8,
               "building.westwidth": 4, "building.west.northdepth": 3,
               "building.west.southheight": 2.5, "building.west.northheight": 5},
        init={"building.width": 8.5, "building.height": 7.2, "building.depth": 9.2,
              "building.westwidth": 3.2, "building.west.northdepth": 3.8,
              "building.west.southheight": 3.1, "building.west.northheight": 4.2},
        camera={"width": 640, "height": 480, "yfov_deg": 45.0, "eye": [-6.0, 9.0, 15.0],
                "target": [4.5, 2.5, 4.0], "up": [0.0, 1.0, 0.0]},
        noise=Noise(shift=0.0, morph=0, blobs=3, blob_radius=12.0), blur=3.0, seed=5),
    "facade": dict(
        grammar=GRAMMARS / "facade.psml",
        truth={"facade.width": 14, "facade.height": 16, "facade.depth": 1.5,
               "floor.height": 3.2, "window.height": 1.8, "window.width": 1.2,
               "window.wallpane": 1.4},
        init={"facade.width": 12.5, "facade.height": 17.5, "facade.depth": 1.2,
              "floor.height": 3.5, "window.height": 1.5, "window.width": 1.45,
              "window.wallpane": 1.2},
        camera={"width": 640, "height": 480, "yfov_deg": 55.0, "eye": [19.0, 5.0, 14.0],
                "target": [7.0, 8.0, 0.0], "up": [0.0, 1.0, 0.0]},
        noise=Noise(shift=0.0, morph=0, blobs=8, blob_radius=14.0), blur=2.0, seed=6),
    "house": dict(
        grammar=GRAMMARS / "house.psml",
        truth={"house.width": 9, "house.depth": 7, "house.wallheight": 3.4, "house.roofheight": 2.6,
               "house.door.width": 1.4, "house.door.height": 1.9},
        init=None,
        camera={"width": 640, "height": 480, "yfov_deg": 50.0, "eye": [15.0, 8.0, 16.0],
                "target": [4.5, 2.5, 3.5], "up": [0.0, 1.0, 0.0]},
        noise=Noise(shift=0.0, morph=0, blobs=4, blob_radius=12.0), blur=2.0, seed=7),
    "silo": dict(
        grammar=GRAMMARS / "silo.psml",
        truth={"silo.radius": 2.4, "silo.height": 9, "silo.bin.height": 4.5, "silo.yard.width": 8},
        init=None,
        camera={"width": 640, "height": 480, "yfov_deg": 50.0, "eye": [12.0, 8.0, 15.0],
                "target": [4.0, 5.0, 2.0], "up": [0.0, 1.0, 0.0]},
        noise=Noise(shift=0.0, morph=0, blobs=4, blob_radius=12.0), blur=2.0, seed=8),
    "mug": dict(
        grammar=GRAMMARS / "mug.psml",
        truth={"mug.diameter": 7.5, "mug.height": 10, "mug.base": 1.0, "mug.handle.reach": 3.2,
               "mug.handle.thickness": 1.4},
        init=None,
        camera={"width": 640, "height": 480, "yfov_deg": 45.0, "eye": [12.0, 5.0, 19.0],
                "target": [5.0, 4.5, 4.0], "up": [0.0, 1.0, 0.0]},
        noise=Noise(shift=0.0, morph=0, blobs=4, blob_radius=12.0), blur=2.0, seed=9),
}  # fmt: skip


def orbit(camera: dict, degrees: float) -> dict:
    """``camera`` turned about the vertical line through its target by ``degrees``."""
    (ex, ey, ez), (tx, _, tz) = camera["eye"], camera["target"]
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    dx, dz = ex - tx, ez - tz
    return {**camera, "eye": [round(tx + c * dx + s * dz, 6), ey, round(tz - s * dx + c * dz, 6)]}


MUG, FACADE = SCENES["mug"], SCENES["facade"]
MUG_ABOVE = {**MUG["camera"], "eye": [4.0, 13.5, 27.0], "target": [4.0, 5.0, 4.0]}  # 20° above, 24.5 away
MULTI_VIEW = {
    "mug_views": dict(MUG, camera=[(name, orbit(MUG_ABOVE, az)) for name, az in
                                   (("front", 65.0), ("back", 185.0), ("left", -55.0))], seed=10),
    "facade_pair": dict(FACADE, camera=[("right", FACADE["camera"]),
                                        ("left", {**FACADE["camera"], "eye": [-5.0, 5.0, 14.0]})], seed=11),
}  # fmt: skip


def main(out: Path = HERE) -> None:
    for name, s in {**SCENES, **MULTI_VIEW}.items():
        path = synthesize(s["grammar"], s["truth"], s["camera"], out / name, init=s["init"],
                          blur_sigma=s["blur"], noise=s["noise"], seed=s["seed"])  # fmt: skip
        print(path)


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE)
