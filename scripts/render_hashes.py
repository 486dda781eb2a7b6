"""Fingerprint every render a reshaping of the code must leave unchanged, or compare two sets.

    python scripts/render_hashes.py OUT.json [--scenes DIR]   # render and hash
    python scripts/render_hashes.py --compare BEFORE.json AFTER.json

It renders, at 64×48, every root layer of `scenes/usd/`, every root of a scene folder with a
`manifest.json` (`--scenes`, default `$WARPSHADE_SHARED_SCENES`, else `../shared/scenes`) and
the acceptance seeds (`tests/oracle/scenegen.py`, 8 seeds with and without shadows), each in
four modes: classic at 1 spp; classic at 4 spp with every light shadowed and every AOV;
physical at 1 spp; physical at 4 spp with 4 light samples, shadows and AOVs. Each render's
image, AOVs and warnings are hashed (sha256 of the float32 bytes), a failing one records its
error line. Run it with the code before a change (`PYTHONPATH=OLD_CHECKOUT`), then after, then
`--compare`: it lists every render whose hash differs and exits 1 if any does.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WIDTH, HEIGHT = 64, 48
MODES = {
    "classic-1": dict(spp=1),
    "classic-4-shadows-aovs": dict(spp=4, shadows=True,
                                   aovs=("depth", "normal", "albedo", "position", "primId",
                                         "instanceId")),
    "physical-1": dict(spp=1, light_units="physical"),
    "physical-4-shadows-aovs": dict(spp=4, shadows=True, light_units="physical",
                                    light_samples=4, aovs=("depth", "normal", "primId")),
}


def stages(scenes: Path, seeds_folder: Path) -> list[tuple[str, str]]:
    """(name, path) of every stage to render."""
    found = [(f"scenes/usd/{p.name}", str(p)) for p in sorted((ROOT / "scenes/usd").glob("*.usd*"))]
    manifest = scenes / "manifest.json"
    if manifest.exists():
        for entry in json.loads(manifest.read_text()):
            for root in entry["roots"]:
                found.append((f"shared/{entry['name']}/{root}", str(scenes / entry["name"] / root)))
    sys.path.insert(0, str(ROOT / "tests" / "oracle"))
    from scenegen import random_scene
    for seed in range(8):
        for shadows in (False, True):
            path = random_scene(seed, str(seeds_folder / f"seed{seed}-{int(shadows)}.usda"),
                                shadows=shadows, width=WIDTH, height=HEIGHT)
            found.append((f"seed/{seed}/{'shadows' if shadows else 'plain'}", path))
    return found


def fingerprint(path: str, mode: dict) -> dict:
    import numpy as np
    import warpshade
    from warpshade.errors import WarpshadeError
    settings = warpshade.RenderSettings(resolution=(WIDTH, HEIGHT), threads=2, **mode)
    try:
        result = warpshade.render_file(path, settings)
    except WarpshadeError as error:
        return {"error": str(error).replace(str(ROOT), "ROOT")}
    digest = hashlib.sha256(np.ascontiguousarray(result.image, dtype=np.float32).tobytes())
    for name in sorted(result.aovs):
        digest.update(name.encode())
        digest.update(np.ascontiguousarray(result.aovs[name], dtype=np.float32).tobytes())
    notes = [line.replace(str(ROOT), "ROOT") for line in result.warnings]
    return {"image": digest.hexdigest(), "coverage": float(result.image[..., 3].mean()),
            "warnings": hashlib.sha256("\n".join(notes).encode()).hexdigest()}


def record(out: Path, scenes: Path) -> None:
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        todo = stages(scenes, Path(tmp))
        for count, (name, path) in enumerate(todo, 1):
            for mode_name, mode in MODES.items():
                results[f"{name} [{mode_name}]"] = fingerprint(path, mode)
            print(f"{count}/{len(todo)} {name}", file=sys.stderr, flush=True)
    out.write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")
    errors = sum("error" in r for r in results.values())
    print(f"{len(results)} renders ({errors} errors) -> {out}")


def compare(before: Path, after: Path) -> int:
    a, b = json.loads(before.read_text()), json.loads(after.read_text())
    differ = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
    for key in differ:
        print(f"differs: {key}\n  before {a.get(key)}\n  after  {b.get(key)}")
    rendered = sum("image" in r for r in a.values())
    print(f"{len(set(a) | set(b))} renders compared ({rendered} images, "
          f"{len(a) - rendered} clean errors): {len(differ)} differ")
    return 1 if differ else 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?", type=Path)
    parser.add_argument("--scenes", type=Path, default=Path(os.environ.get(
        "WARPSHADE_SHARED_SCENES", ROOT.parent / "shared" / "scenes")))
    parser.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"))
    args = parser.parse_args(argv)
    if args.compare:
        return compare(*args.compare)
    if args.out is None:
        parser.error("give OUT.json or --compare BEFORE AFTER")
    record(args.out, args.scenes)
    return 0


if __name__ == "__main__":
    sys.exit(main())
