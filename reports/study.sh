#!/usr/bin/env bash
# The blur-detector study on the data at hand, reproducibly: build the graded pair datasets, collect every real
# labelled source, rank the offline panel and the learned detector, compute the detector-user statistics, write reports/study/.
# Run from the repository root after ./run.sh setup. The graded grid is 6 amounts x 3 types x 4 sensor conditions
# (72 combinations): the 500 bundled 7-Scenes frames at stride 5 from frame 8 give 99 pairs (N_7SCENES caps them),
# the demo 72; with them 32 Levin pairs, the GoPro pair, 15 real blurry photographs and the labelled TUM frames.
# Measured on 2 cores (2026-12-20): 3 min 13 s for the whole script (2026-12-21, scores cached: 13 s). N_7SCENES, N_DEMO, METRICS:
# smaller smoke runs.
set -euo pipefail
cd "$(dirname "$0")/.."
BB=.venv/bin/blurbench
PY=.venv/bin/python
SHARED=${SHARED:-../shared/data}
WORK=${WORK:-out/study}
OUT=${OUT:-reports/study}
N_7SCENES=${N_7SCENES:-288}   # pairs per graded set (a smoke test may lower them; the committed study uses these)
N_DEMO=${N_DEMO:-72}
METRICS=${METRICS:-}          # empty: the whole offline panel and the learned detector (learned_cnn)
AMOUNTS=0.5,1,2,4,8,16            # blur-path length (motion) / mean circle-of-confusion radius (defocus), pixels
CONDITIONS=clean,noise,jpeg,noise+jpeg   # applied to the sharp and the blurry image of a pair alike
mkdir -p "$WORK"
if [ -z "$METRICS" ]; then
  METRICS=$($PY -c "from blurbench.metrics.scoring import offline_panel; \
print(','.join(offline_panel() + ['learned_cnn']))")
fi
# 1. semi-synthetic, the paper's recipe at graded amounts: real 7-Scenes RGB-D frames, 17 sub-frames re-projected
#    and averaged in linear light over an exposure scaled to each blur-path length; defocus by the thin lens with
#    the f-number solved for each radius; the mid-exposure (real) frame is the sharp reference
$BB -q synthesize --seq "$SHARED/7scenes_redkitchen" --pairs --pair-types motion,defocus,mixed \
  --pair-amounts "$AMOUNTS" --pair-conditions "$CONDITIONS" --subframes 17 --stride 5 --start 8 --max-frames "$N_7SCENES" \
  --focal-length-mm 25 --focus-m 1.0 --seed 1 --workers 2 --no-preview --resume --out "$WORK/7scenes-graded"
# 2. the demo scene (exact rendering) at 320x240, the same grid once
$BB -q synthesize --seq demo --width 320 --height 240 --num-frames 300 --stride 4 --max-frames "$N_DEMO" --pairs \
  --pair-types motion,defocus,mixed --pair-amounts "$AMOUNTS" --pair-conditions "$CONDITIONS" --subframes 17 \
  --focal-length-mm 25 --focus-m 0.8 --seed 2 --workers 2 --no-preview --resume --out "$WORK/demo-graded"
# 3. real TUM fr3_office frames labelled by the I2-SLAM lists (sharp: in the sharp list; blurry: a keyframe not in
#    it; others unlabelled), a frame's index taken as its position in the association list (unverified mapping)
$PY - "$SHARED" "$WORK/tum_fr3_office_labels.csv" <<'PYEOF'
import sys
from pathlib import Path
from blurbench.metrics.rank import association_positions, labels_from_frame_lists, write_labels
shared, out = Path(sys.argv[1]), Path(sys.argv[2])
imgs = sorted((shared / "tum_fr3_office_rgb17" / "rgb").glob("*.png"))
pos = association_positions(imgs, shared / "tum_associations" / "fr3_office.txt")
lab = labels_from_frame_lists(imgs, pos, shared / "i2slam_sharp_frames" / "fr3_office_indices_sharp.txt",
                              shared / "i2slam_sharp_frames" / "fr3_office_indices.txt", "tum_fr3_office")
write_labels(out, lab)
print(f"tum_fr3_office: {sum(x.label == 'sharp' for x in lab)} sharp, {sum(x.label == 'blurry' for x in lab)} "
      f"blurry of {len(imgs)} frames labelled")
PYEOF
# 4. rank: the graded sets, the real pairs (GoPro, Levin camera shake) and the real unpaired labels (GoPro blurry
#    frames, Levin's real blurry photographs, the TUM frames)
$BB -q rank-metrics --pairs "$WORK/7scenes-graded" --pairs "$WORK/demo-graded" --pairs "$SHARED/gopro_pairs" \
  --pairs "$SHARED/levin09_camera_shake" \
  --labels "blurry=$SHARED/gopro_blurry_examples/blur_lin" --labels "blurry=$SHARED/gopro_blurry_examples/blur_gamma" \
  --labels "blurry=$SHARED/levin09_camera_shake/real_blurry_no_reference" \
  --labels "$WORK/tum_fr3_office_labels.csv" --metrics "$METRICS" --workers 2 --out "$OUT"
