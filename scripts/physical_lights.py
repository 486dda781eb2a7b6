"""docs/images/physical_lights.png: the luxtest_usdlux scenes of ../shared/scenes (or
$WARPSHADE_SHARED_SCENES) in classic and in physical light units, every light casting shadows.

    .venv/bin/python scripts/physical_lights.py [--size 240] [--spp 4] [--light-samples 16]

Top row classic (Is, no falloff; rect, disk and cylinder lights are point lights at their centre,
rect and disk lighting only their −Z side), bottom row physical (inverse square, sizes, soft
shadows of the small tilted card). One frame per scene, chosen where the light is largest, and a
ShapingAPI spot (cone 45°, softness 0.5) in both units.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENES = Path(os.environ.get("WARPSHADE_SHARED_SCENES", ROOT.parent / "shared" / "scenes"))

import warpshade  # noqa: E402
from warpshade.film import tone_map  # noqa: E402

# (root layer, frame, caption): radius 0.5, width 2, radius 0.5, radius 0.5, angle 80°, and
# the sphere light's ShapingAPI cone of 45°, softness 0.5.
PANELS = [("sphere", 10, "SphereLight r = 0.5"), ("rect", 10, "RectLight 2 × 2"),
          ("disk", 10, "DiskLight r = 0.5"), ("cylinder", 10, "CylinderLight r = 0.5"),
          ("distant", 15, "DistantLight angle 80°"),
          ("sphere", 28, "SphereLight, ShapingAPI\ncone 45°, softness 0.5")]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=240)
    parser.add_argument("--spp", type=int, default=4)
    parser.add_argument("--light-samples", type=int, default=16)
    parser.add_argument("--out", default=str(ROOT / "docs" / "images" / "physical_lights.png"))
    args = parser.parse_args(argv)
    logging.getLogger("warpshade").setLevel(logging.ERROR)
    folder = SCENES / "luxtest_usdlux" / "usd"
    if not folder.exists():
        print(f"physical_lights: {folder} not found (set WARPSHADE_SHARED_SCENES)",
              file=sys.stderr)
        return 1
    fig, axes = plt.subplots(2, len(PANELS), figsize=(2.4 * len(PANELS), 5.0))
    for column, (name, frame, caption) in enumerate(PANELS):
        for row, units in enumerate(("classic", "physical")):
            result = warpshade.render_file(str(folder / f"{name}.usda"), warpshade.RenderSettings(
                resolution=(args.size, args.size), time=float(frame), spp=args.spp,
                shadows=True, light_units=units, light_samples=args.light_samples))
            ax = axes[row, column]
            ax.imshow(tone_map(result.image))
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(f"{caption}\n(frame {frame})", fontsize=8)
            if column == 0:
                ax.set_ylabel(f"--light-units {units}", fontsize=8)
    fig.suptitle(f"luxtest_usdlux, {args.size}x{args.size}, {args.spp} spp, "
                 f"{args.light_samples} light samples, --shadows", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out, dpi=100)
    print(f"physical_lights: wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
