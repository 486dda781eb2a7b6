#!/usr/bin/env bash
# The README's pictures (docs/images/): the previews of the demo scenes in scenes/usd/, and,
# given a scene folder with a manifest.json (docs/testing.md), the contact sheet of its root
# layers and its luxtest scenes in classic and physical light units.
#
#   bash scripts/previews.sh [SCENE_FOLDER]    # default folder: $WARPSHADE_SHARED_SCENES
#
# The scene folder's pictures need matplotlib: .venv/bin/pip install -e '.[bench]'.
# (docs/images/dashboard.png comes from scripts/dashboard_screenshot.py.)
set -euo pipefail
scenes="${1:-${WARPSHADE_SHARED_SCENES:-}}"
if [ -n "$scenes" ]; then scenes="$(realpath "$scenes")"; fi
cd "$(dirname "$0")/.."
mkdir -p docs/images build
for scene in cornell_box showcase shadows; do
  .venv/bin/warpshade render "scenes/usd/$scene.usda" -o "build/$scene.exr" \
    --spp 4 --preview "docs/images/$scene.png"
done
if [ -z "$scenes" ]; then
  echo "previews: no scene folder (argument or WARPSHADE_SHARED_SCENES): contact sheet and" \
       "physical lights left as they are" >&2
  exit 0
fi
if [ ! -f "$scenes/manifest.json" ]; then
  echo "previews: $scenes/manifest.json not found" >&2
  exit 1
fi
if ! .venv/bin/python -c "import matplotlib" 2>/dev/null; then
  echo "previews: the scene folder's pictures need matplotlib: .venv/bin/pip install -e '.[bench]'" >&2
  exit 1
fi
.venv/bin/python bench/contact_sheet.py --scenes "$scenes"
WARPSHADE_SHARED_SCENES="$scenes" .venv/bin/python scripts/physical_lights.py
