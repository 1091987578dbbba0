"""Regenerate the synthetic scenes in datasets/ (fixed seeds): ``python datasets/make_datasets.py``.

three_blocks: the paper's figure 5 (Algorithm 1; labels background, south, north, east).
facade: figure 6 / Table I (an oblique, non-rectified view; noisier labelling).
"""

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
        noise=Noise(shift=2.0, morph=2, blobs=3, blob_radius=12.0), blur=3.0, seed=5),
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
        noise=Noise(shift=3.0, morph=2, blobs=8, blob_radius=14.0), blur=2.0, seed=6),
}  # fmt: skip


def main() -> None:
    for name, s in SCENES.items():
        path = synthesize(s["grammar"], s["truth"], s["camera"], HERE / name, init=s["init"],
                          blur_sigma=s["blur"], noise=s["noise"], seed=s["seed"])  # fmt: skip
        print(path)


if __name__ == "__main__":
    main()
