#!/usr/bin/env bash
# Make docs/img/rerun_viewer.png: a short run opened in the native Rerun viewer under Xvfb.
#   docs/screenshot.sh            (needs: apt-get install xvfb xauth libgl1-mesa-dri mesa-vulkan-drivers)
set -euo pipefail
cd "$(dirname "$0")/.."
run=$(mktemp -d)/run
.venv/bin/skillbus learn tasks/paper_5_1.toml --updates 40 --seed 0 --out "$run" --no-progress
# The viewer renders with the CPU (mesa): no GPU needed.
xvfb-run -a -s "-screen 0 1800x1100x24" \
  .venv/bin/rerun "$run/recording.rrd" --window-size 1800x1100 --screenshot-to docs/img/rerun_viewer.png

# The viewer renders at twice the window size (HiDPI); keep the committed file small.
.venv/bin/python - <<'PY'
from PIL import Image
img = Image.open("docs/img/rerun_viewer.png").convert("RGB")
img = img.resize((1600, round(1600 * img.height / img.width)), Image.LANCZOS)
img.quantize(colors=192, method=Image.Quantize.MEDIANCUT).save("docs/img/rerun_viewer.png", optimize=True)
PY
echo "wrote docs/img/rerun_viewer.png"
