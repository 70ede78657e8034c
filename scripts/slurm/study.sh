#!/usr/bin/env bash
# Run the valuerl study on a Slurm cluster: one job array per stage, one array task per unit,
# each stage's array starting when the previous one has finished, then the report.
#
#   scripts/slurm/study.sh CONFIG RUN_DIR [--local]
#
# CONFIG is a study config (e.g. configs/quick.toml), RUN_DIR a directory every node sees.
# With --local the same commands run one after another on this machine instead of being
# submitted (what the test suite does on configs/smoke.toml). VALUERL names the binary
# (default: valuerl on the PATH); SBATCH_ARGS adds options to every sbatch (partition,
# time, cpus-per-task, ...).
set -euo pipefail
config=$1
run=$2
mode=${3:-slurm}
valuerl=${VALUERL:-valuerl}
mkdir -p "$run"
units=$("$valuerl" run --config "$config" --out "$run" --list-units)
previous=""
for stage in generate value annotate metrics policy eval online; do
  list="$run/units-$stage.txt"
  awk -v s="$stage" '$1 == s { print $2 }' <<<"$units" >"$list"
  n=$(wc -l <"$list")
  if [ "$n" -eq 0 ]; then
    continue
  fi
  if [ "$mode" = --local ]; then
    while read -r unit; do
      "$valuerl" run --config "$config" --out "$run" --unit "$unit"
    done <"$list"
  else
    # Array task i runs the i-th unit of the stage's list.
    previous=$(sbatch --parsable ${SBATCH_ARGS:-} ${previous:+--dependency=afterok:$previous} \
      --array="1-$n" --job-name="valuerl-$stage" \
      --wrap "\"$valuerl\" run --config \"$config\" --out \"$run\" --unit \"\$(sed -n \${SLURM_ARRAY_TASK_ID}p '$list')\"")
    echo "submitted $stage: $n units, job $previous"
  fi
done
if [ "$mode" = --local ]; then
  "$valuerl" report "$run"
else
  job=$(sbatch --parsable ${SBATCH_ARGS:-} ${previous:+--dependency=afterok:$previous} \
    --job-name=valuerl-report --wrap "\"$valuerl\" report \"$run\"")
  echo "submitted report: job $job; it writes $run/report/report.md"
fi
