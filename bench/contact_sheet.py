"""A contact sheet of every root layer of a scene folder: docs/images/contact_sheet.png, one tile
per root with its name; a root that cannot render shows its one-line error.

    python bench/contact_sheet.py [--scenes DIR] [--size 160x120] [--spp 4] [--out PNG]

The folder (`--scenes`, default `$WARPSHADE_SHARED_SCENES`, else `shared/scenes` beside the
checkout) holds a `manifest.json`: a list of entries, each with a `name` (its sub-folder) and
the `roots` to render, paths inside that sub-folder (docs/testing.md).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SCENES = os.environ.get("WARPSHADE_SHARED_SCENES",
                                str(ROOT.parent / "shared" / "scenes"))

import warpshade  # noqa: E402
from warpshade.film import tone_map  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default=DEFAULT_SCENES,
                        help="scene folder with a manifest.json (default $WARPSHADE_SHARED_SCENES)")
    parser.add_argument("--size", default="160x120")
    parser.add_argument("--spp", type=int, default=4)
    parser.add_argument("--out", default=str(ROOT / "docs" / "images" / "contact_sheet.png"))
    args = parser.parse_args(argv)
    width, height = (int(v) for v in args.size.split("x"))
    logging.getLogger("warpshade").setLevel(logging.ERROR)
    scenes = Path(args.scenes)
    manifest = scenes / "manifest.json"
    if not manifest.is_file():
        print(f"contact_sheet: {manifest} not found: set WARPSHADE_SHARED_SCENES or pass "
              "--scenes DIR", file=sys.stderr)
        return 1
    roots = [(e["name"], r) for e in json.loads(manifest.read_text()) for r in e["roots"]]
    cols = 6
    rows = (len(roots) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 2.6, rows * 2.3))
    for ax in axes.ravel():
        ax.axis("off")
    rendered = 0
    for ax, (name, root) in zip(axes.ravel(), roots):
        label = f"{name}/{root}"
        try:
            result = warpshade.render_file(str(scenes / name / root), warpshade.RenderSettings(
                resolution=(width, height), spp=args.spp))
            ax.imshow(tone_map(result.image))
            rendered += 1
        except warpshade.WarpshadeError as error:
            ax.imshow(np.full((height, width, 3), 40, np.uint8))
            ax.text(0.5, 0.5, "\n".join(textwrap.wrap(str(error).split(": ")[-1], 28)),
                    color="white", ha="center", va="center", fontsize=6,
                    transform=ax.transAxes)
        ax.set_title("\n".join(textwrap.wrap(label, 34)), fontsize=6)
    fig.suptitle(f"warpshade: {rendered} of {len(roots)} root layers of the scene folder, "
                 f"{width}x{height}, {args.spp} spp (stage cameras, else framing)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.4 / fig.get_figheight()))  # room for the title
    fig.savefig(args.out, dpi=100)
    print(f"{args.out}: {rendered}/{len(roots)} rendered")
    return 0


if __name__ == "__main__":
    sys.exit(main())
