#!/usr/bin/env bash
# Runs the README's command blocks as written, one line at a time, in the current folder (the
# root of a fresh clone, its venv active), and times each line. A line that fails stops the tour:
# the lines after it need what it makes. Usage: bash docs/results/readme/tour.sh OUT
# OUT gets tour.log (command, exit code, seconds per line) and NN.txt (each line's stdout+stderr).
set -uo pipefail
out=$1
mkdir -p "$out"
log="$out/tour.log"
block() {  # the first ```bash block after the heading $1
  awk -v h="$1" '$0 == h {f = 1} f && /^```bash$/ {b = 1; next} b && /^```$/ {exit} b' README.md
}
{ echo "# rgbx README tour, $(date -u +%FT%TZ), commit $(git rev-parse HEAD)$(git diff --quiet || echo +dirty)"
  echo "# $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc --all) cores, OMP_NUM_THREADS=${OMP_NUM_THREADS:-unset}"
} > "$log"
n=0
while IFS= read -r line; do
  case "$line" in ''|'#'*) continue ;; esac
  n=$((n + 1))
  start=$(date +%s.%N)
  bash -c "$line" < /dev/null > "$out/$(printf %02d $n).txt" 2>&1
  rc=$?
  secs=$(python -c "import sys; print(f'{float(sys.argv[2]) - float(sys.argv[1]):.0f}')" "$start" "$(date +%s.%N)")
  printf '%02d rc=%d %5ss  %s\n' "$n" "$rc" "$secs" "$line" | tee -a "$log"
  [ "$rc" -eq 0 ] || exit "$rc"
done < <(block "## Using it")
