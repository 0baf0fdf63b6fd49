#!/usr/bin/env bash
# Standard synthetic training/test splits in the OmniMVS layout (docs/synthetic_data.md).
#
#   scripts/make_synth_splits.sh [ROOT]        (or SYNTH_ROOT=... ; default /work/data_synth)
#
# Writes, at 384x400 fisheye / 320x640 GT through the packaged Sunny rig:
#   ROOT/synth_things      train 1-1600, val 1801-1950, test 2001-2100 (splits.yaml)   seed 0
#   ROOT/synth_things-occ  the test frames, occluded (DESIGN.md section 6)
#   ROOT/synth_indoor      test 1-50, val 201-250 (INDOOR_VAL)          seed 1
#   ROOT/synth_indoor-occ  the test frames, occluded
#   ROOT/synth_outdoor     test 1-50, val 201-250 (OUTDOOR_VAL)         seed 2
#   ROOT/synth_outdoor-occ
#   ROOT/synth_mixed       train 1-600 (MIXED_TRAIN; none if 0)           seed 3
#   ROOT/synth_things2     train 1-1600 (THINGS2_TRAIN; none if 0)        seed 4: more things scenes
#   ROOT/synth_mixed2      train 1-1000 (MIXED2_TRAIN; none if 0)         seed 5: more mixed scenes
# The val splits pick between training runs (things, indoor and outdoor val: a run is chosen on
# all three), so the test splits stay unseen until the end. synth_things2 and synth_mixed2 came
# with runs 32 and 33; the shipped weights' last runs, 19 and 21-31, trained on synth_things and
# synth_mixed only (runs 1-18 on those of commit a655bc8, before the things enclosure fix), and
# were chosen on things val alone.
# About 5250 frames: ~38 min at the measured 140 frames/min on one core (~55-90 min under load). Re-running resumes (complete frames are skipped).
# JOBS=N renders with N worker processes (--workers N, one thread each; 0 = every available CPU):
# byte-identical output, speed-up about linear in free cores (expected ~38 min / JOBS plus a few
# seconds of worker start-up per call, e.g. JOBS=16 on a 16-core box: ~3 min).
# Env: PYTHON (default: the checkout's .venv/bin/python, as .ci/run creates it), JOBS (1), SIZE ("384 400"), THINGS_TRAIN (1600),
#      THINGS_TEST (100), THINGS_TEST_START (2001), THINGS_VAL (150), THINGS_VAL_START (1801), INDOOR_TEST (50), OUTDOOR_TEST (50),
#      INDOOR_VAL (50), OUTDOOR_VAL (50), SCENE_VAL_START (201: indoor and outdoor val), MIXED_TRAIN (600),
#      THINGS2_TRAIN (1600), MIXED2_TRAIN (1000).
set -euo pipefail

here="$(cd "$(dirname "$0")/.." && pwd)"
ROOT="$(realpath -m "${1:-${SYNTH_ROOT:-/work/data_synth}}")"  # before the cd below: relative to the caller
PYTHON="${PYTHON:-$here/.venv/bin/python}"
JOBS="${JOBS:-1}"
SIZE="${SIZE:-384 400}"
THINGS_TRAIN="${THINGS_TRAIN:-1600}"
THINGS_TEST_START="${THINGS_TEST_START:-2001}"
THINGS_TEST="${THINGS_TEST:-100}"
THINGS_VAL_START="${THINGS_VAL_START:-1801}"
THINGS_VAL="${THINGS_VAL:-150}"
INDOOR_TEST="${INDOOR_TEST:-50}"
OUTDOOR_TEST="${OUTDOOR_TEST:-50}"
INDOOR_VAL="${INDOOR_VAL:-50}"
OUTDOOR_VAL="${OUTDOOR_VAL:-50}"
SCENE_VAL_START="${SCENE_VAL_START:-201}"
MIXED_TRAIN="${MIXED_TRAIN:-600}"
THINGS2_TRAIN="${THINGS2_TRAIN:-1600}"
MIXED2_TRAIN="${MIXED2_TRAIN:-1000}"

cd "$here"
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1  # one thread per process
synth() { "$PYTHON" -m freeomnimvs_ros.core.data.synth.cli --size $SIZE --resume --workers "$JOBS" "$@"; }

synth --scene things --seed 0 --frames "$THINGS_TRAIN" --start-index 1 --split-name train \
      --out "$ROOT/synth_things" --preview
synth --scene things --seed 0 --frames "$THINGS_TEST" --start-index "$THINGS_TEST_START" --split-name test \
      --out "$ROOT/synth_things" --occlusion
synth --scene things --seed 0 --frames "$THINGS_VAL" --start-index "$THINGS_VAL_START" --split-name val \
      --out "$ROOT/synth_things"
synth --scene indoor --seed 1 --frames "$INDOOR_TEST" --split-name test --out "$ROOT/synth_indoor" --occlusion --preview
synth --scene outdoor --seed 2 --frames "$OUTDOOR_TEST" --split-name test --out "$ROOT/synth_outdoor" --occlusion --preview
# val after test in the same folders (indices far from the test frames', each frame its own scene)
if [ "$INDOOR_VAL" -gt 0 ]; then
  synth --scene indoor --seed 1 --frames "$INDOOR_VAL" --start-index "$SCENE_VAL_START" --split-name val --out "$ROOT/synth_indoor"
fi
if [ "$OUTDOOR_VAL" -gt 0 ]; then
  synth --scene outdoor --seed 2 --frames "$OUTDOOR_VAL" --start-index "$SCENE_VAL_START" --split-name val --out "$ROOT/synth_outdoor"
fi
if [ "$MIXED_TRAIN" -gt 0 ]; then
  synth --scene mixed --seed 3 --frames "$MIXED_TRAIN" --split-name train --out "$ROOT/synth_mixed" --preview
fi
if [ "$THINGS2_TRAIN" -gt 0 ]; then
  synth --scene things --seed 4 --frames "$THINGS2_TRAIN" --split-name train --out "$ROOT/synth_things2" --preview
fi
if [ "$MIXED2_TRAIN" -gt 0 ]; then
  synth --scene mixed --seed 5 --frames "$MIXED2_TRAIN" --split-name train --out "$ROOT/synth_mixed2" --preview
fi
echo "synthetic splits ready under $ROOT"
