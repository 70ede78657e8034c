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
# time, cpus-per-task, ...). SHARDS=N (default 1) splits every annotation and evaluation
# unit into N tasks by episode (`--shard I/N`), merged by one more task per unit.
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
  shards=1
  if [ "$stage" = annotate ] || [ "$stage" = eval ]; then
    shards=${SHARDS:-1}
  fi
  if [ "$mode" = --local ]; then
    while read -r unit; do
      if [ "$shards" -gt 1 ]; then
        for ((i = 0; i < shards; i++)); do
          "$valuerl" run --config "$config" --out "$run" --unit "$unit" --shard "$i/$shards"
        done
      fi
      "$valuerl" run --config "$config" --out "$run" --unit "$unit"
    done <"$list"
  else
    if [ "$shards" -gt 1 ]; then
      # Array task t runs shard (t-1) % SHARDS of unit (t-1) / SHARDS + 1 of the list; the
      # stage's array below then merges each unit's shards.
      previous=$(sbatch --parsable ${SBATCH_ARGS:-} ${previous:+--dependency=afterok:$previous} \
        --array="1-$((n * shards))" --job-name="valuerl-$stage-shards" \
        --wrap "t=\$((SLURM_ARRAY_TASK_ID - 1)); \"$valuerl\" run --config \"$config\" --out \"$run\" --unit \"\$(sed -n \$((t / $shards + 1))p '$list')\" --shard \"\$((t % $shards))/$shards\"")
      echo "submitted $stage shards: $n units x $shards shards, job $previous"
    fi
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
