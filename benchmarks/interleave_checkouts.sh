#!/usr/bin/env bash
# Forward-pass latency of two checkouts, interleaved round by round, for a machine whose speed drifts.
#
#   benchmarks/interleave_checkouts.sh OLD_CHECKOUT NEW_CHECKOUT [ROUNDS] [bench_model.py options...]
#
# e.g. git worktree add /tmp/before dde3814
#      benchmarks/interleave_checkouts.sh /tmp/before . 3 --threads 2 --precision fp32
# Each round runs benchmarks/bench_model.py --preset cpu --runs 10 of OLD, then of NEW (each checkout's
# own script and package), and prints their median lines side by side; compare within a round.
# Env: PYTHON (default: .venv/bin/python of this checkout).
set -euo pipefail
if [ $# -lt 2 ]; then
  sed -n '2,9p' "$0" >&2
  exit 2
fi
here="$(cd "$(dirname "$0")/.." && pwd)"
old="$(cd "$1" && pwd)"
new="$(cd "$2" && pwd)"
rounds="${3:-3}"
shift $(( $# >= 3 ? 3 : 2 ))
PYTHON="${PYTHON:-$here/.venv/bin/python}"

median_line() {  # checkout, options... -> "median ... ms  min ... ms  max ... ms over N runs"
  PYTHONPATH="$1" "$PYTHON" "$1/benchmarks/bench_model.py" --preset cpu --runs 10 "${@:2}" | grep '^median'
}
for r in $(seq 1 "$rounds"); do
  echo "round $r/$rounds"
  echo "  old ($old): $(median_line "$old" "$@")"
  echo "  new ($new): $(median_line "$new" "$@")"
done
