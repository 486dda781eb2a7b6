#!/usr/bin/env bash
# Render the demo scenes to the PNG previews the README shows (docs/images/).
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p docs/images build
for scene in cornell_box showcase shadows; do
  .venv/bin/warpshade render "scenes/usd/$scene.usda" -o "build/$scene.exr" \
    --spp 4 --preview "docs/images/$scene.png"
done
