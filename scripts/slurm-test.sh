#!/usr/bin/env bash
# The sweep machinery against a real Slurm: a one-node cluster on this machine (Debian's
# slurm-wlm and munge, installed where they are missing), started here and stopped at the end.
#
#   1. `cargo xtask reproduce toy --seeds 2` with the local runner, then the same sweep with
#      `--slurm --submit`: the summary's recovery counts and every run's metrics.csv and
#      visits.csv must be the same.
#   2. A longer toy sweep on Slurm in which one running task is requeued part-way
#      (`scontrol requeue`) and another gets the signal that Slurm sends before a time limit
#      (SIGUSR1 to the script): midl stops each with a checkpoint, the requeued tasks resume, and
#      their outputs must equal those of the same runs never interrupted.
#
# It needs root (apt-get, the daemons) and writes only under a temporary folder, apart from
# the packages and munge's key. The daemons it starts are stopped by their process ids on any
# exit; a Slurm already running here is left alone and the test refuses to start.
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."
repo=$PWD
started_at=$SECONDS

say() { printf '[slurm-test %3d s] %s\n' $((SECONDS - started_at)) "$*"; }
fail() { say "FAILED: $*" >&2; exit 1; }

[ "$(id -u)" = 0 ] || fail "it needs root, to install Slurm and munge and start their daemons"

tmp=$(mktemp -d /tmp/midl-slurm-test.XXXXXX)
pids=()

# Stops the daemons this script started, each by its process id once its name is checked, the
# compute daemon first; removes the temporary folder unless KEEP=1.
cleanup() {
  local status=$? pid name i
  if command -v squeue >/dev/null && [ -n "${SLURM_CONF:-}" ] && [ -f "$SLURM_CONF" ]; then
    scancel --me >/dev/null 2>&1 || true
  fi
  for ((i = ${#pids[@]} - 1; i >= 0; i--)); do
    pid=${pids[i]%%:*}
    name=${pids[i]#*:}
    if [ "$(cat "/proc/$pid/comm" 2>/dev/null)" = "$name" ]; then
      kill -TERM "$pid" 2>/dev/null || true
      for _ in $(seq 50); do
        grep -q '^State:.*Z' "/proc/$pid/status" 2>/dev/null && break
        [ -e "/proc/$pid" ] || break
        sleep 0.1
      done
    fi
  done
  if [ "${KEEP:-0}" = 1 ] || [ "$status" != 0 ]; then
    say "logs and run folders kept in $tmp"
  else
    rm -rf "$tmp"
  fi
  exit "$status"
}
trap cleanup EXIT

# ---- Slurm and munge -----------------------------------------------------------------------

if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null ||
  ! command -v sbatch >/dev/null || ! command -v munged >/dev/null; then
  say "installing slurm-wlm and munge"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends slurm-wlm munge >/dev/null
fi

alive() { [ -e "/proc/$1" ] && ! grep -q '^State:.*Z' "/proc/$1/status" 2>/dev/null; }
for f in /run/slurmctld.pid /run/slurmd.pid; do
  if [ -f "$f" ] && alive "$(cat "$f")"; then
    fail "a Slurm daemon is already running here ($f); stop it first"
  fi
done

# munge: the packages' postinst wrote a key; a running munged (of anyone) is used as it is.
if [ ! -f /etc/munge/munge.key ]; then
  mungekey --create
fi
chown munge:munge /etc/munge/munge.key
chmod 0400 /etc/munge/munge.key
if ! munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
  install -d -o munge -g munge -m 0755 /run/munge
  runuser -u munge -- /usr/sbin/munged
  for _ in $(seq 50); do [ -f /run/munge/munged.pid ] && break; sleep 0.1; done
  pids+=("$(cat /run/munge/munged.pid):munged")
  munge -n | unmunge >/dev/null || fail "munged does not answer"
fi

# The cluster's files live in the temporary folder; SLURM_CONF points every daemon and client
# (and, through the jobs' environment, the scripts' scontrol) at its config.
export SLURM_CONF=$tmp/slurm.conf
mkdir -p "$tmp/state" "$tmp/spool" "$tmp/log"
mem=$(slurmd -C | sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p')
cpus=$(nproc)
cat >"$SLURM_CONF" <<EOF
ClusterName=midltest
SlurmctldHost=localhost
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
MpiDefault=none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
StateSaveLocation=$tmp/state
SlurmdSpoolDir=$tmp/spool
SlurmctldPidFile=$tmp/slurmctld.pid
SlurmdPidFile=$tmp/slurmd.pid
SlurmctldLogFile=$tmp/log/slurmctld.log
SlurmdLogFile=$tmp/log/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
SchedulerParameters=batch_sched_delay=0
DependencyParameters=kill_invalid_depend
MinJobAge=600
MailProg=/bin/true
NodeName=localhost CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF

say "starting slurmctld and slurmd ($cpus CPUs)"
/usr/sbin/slurmctld -D -c >"$tmp/log/slurmctld.stdout" 2>&1 </dev/null &
pids+=("$!:slurmctld")
for _ in $(seq 100); do scontrol ping 2>/dev/null | grep -q UP && break; sleep 0.1; done
scontrol ping | grep -q UP || fail "slurmctld did not come up (see $tmp/log)"
/usr/sbin/slurmd -D -N localhost >"$tmp/log/slurmd.stdout" 2>&1 </dev/null &
pids+=("$!:slurmd")
for _ in $(seq 100); do [ "$(sinfo -h -N -o %t)" = idle ] && break; sleep 0.1; done
[ "$(sinfo -h -N -o %t)" = idle ] || fail "the node is $(sinfo -h -N -o %t), not idle"

# Waits until job $1 has left the queue (an unknown id counts as gone), at most $2 seconds.
wait_job() {
  local job=$1 limit=$2 start=$SECONDS
  while squeue -h -j "$job" 2>/dev/null | grep -q .; do
    ((SECONDS - start < limit)) || fail "job $job still queued after $limit s: $(squeue -h -j "$job")"
    sleep 1
  done
}

# The table of the toy's summary in $1 without the time column: experiment, all four
# recovered, winds recovered per seed, skills apart.
counts() {
  awk -F'|' '/^\| experiment /{on = 1; next} on && /^\| ---/{next}
    on && /^\|/{print $2 "|" $3 "|" $4 "|" $5; next} on{exit}' "$1/summary.md"
}

# ---- 0. without sbatch on PATH, --submit says so --------------------------------------------

cargo build --release --locked -p xtask 2>/dev/null
cargo_dir=$(dirname "$(command -v cargo)")
if env PATH="$cargo_dir" cargo xtask reproduce toy --seeds 1 --slurm --submit --out "$tmp/nosbatch" \
  >/dev/null 2>"$tmp/nosbatch.log"; then
  fail "--submit without sbatch on PATH succeeded"
fi
grep -q "needs Slurm's \`sbatch\`, and there is none on PATH" "$tmp/nosbatch.log" ||
  fail "--submit without sbatch did not say so: $(cat "$tmp/nosbatch.log")"
say "without sbatch on PATH, --submit says so and fails"

# ---- 1. the local runner and Slurm give the same sweep --------------------------------------

say "building, then the toy's sweep with the local runner"
cargo xtask reproduce toy --seeds 2 --out "$tmp/local" 2>"$tmp/local.log" || {
  cat "$tmp/local.log" >&2
  fail "the local sweep failed"
}

say "the same sweep on Slurm"
cargo xtask reproduce toy --seeds 2 --slurm --submit --out "$tmp/slurm" >"$tmp/submit.out" 2>"$tmp/submit.log" || {
  cat "$tmp/submit.log" >&2
  fail "writing or submitting the scripts failed"
}
cat "$tmp/submit.out"
aggregate=$(awk '$1 == "aggregate" { print $2 }' "$tmp/submit.out")
[ -n "$aggregate" ] || fail "no aggregation job id in: $(cat "$tmp/submit.out")"
wait_job "$aggregate" 300
[ -f "$tmp/slurm/summary.md" ] || fail "the aggregation job wrote no summary: $(cat "$tmp"/slurm/slurm/logs/aggregate-*.out)"
cargo xtask sweep status "$tmp/slurm" 2>/dev/null | tee "$tmp/status.out"
# The toy's manifest: one run per row and seed (two seeds here).
runs=$(sed -n 's/^reproduce toy in .*: \([0-9]*\) runs$/\1/p' "$tmp/status.out")
[ -n "$runs" ] || fail "sweep status names no run count: $(cat "$tmp/status.out")"
grep -Eq "^  done +${runs}\$" "$tmp/status.out" || fail "not all $runs runs are done"
if ! diff <(counts "$tmp/local") <(counts "$tmp/slurm"); then
  fail "the recovery counts of the Slurm sweep differ from the local runner's"
fi
[ "$(counts "$tmp/local" | wc -l)" = $((runs / 2)) ] || fail "the summary has not $((runs / 2)) rows: $(counts "$tmp/local")"
for run in "$tmp"/local/runs/*/; do
  id=$(basename "$run")
  for f in metrics.csv visits.csv config.toml; do
    cmp -s "$run/$f" "$tmp/slurm/runs/$id/$f" || fail "$id/$f differs between the local runner and Slurm"
  done
done
say "same counts and the same metrics.csv, visits.csv and config.toml in all $runs runs"

# ---- 2. tasks stopped part-way end with the bytes of uninterrupted runs --------------------

steps=60000
sweep=(--seeds 1 --paper-only --set "pretrain.steps=$steps")
say "a longer sweep ($steps steps a run) on Slurm; two tasks stopped part-way"
cargo xtask reproduce toy "${sweep[@]}" --slurm --submit --out "$tmp/requeue" >"$tmp/requeue.out" 2>"$tmp/requeue.log" || {
  cat "$tmp/requeue.log" >&2
  fail "submitting the longer sweep failed"
}
pretrain=$(awk '$1 == "pretrain" { print $2 }' "$tmp/requeue.out")
aggregate=$(awk '$1 == "aggregate" { print $2 }' "$tmp/requeue.out")
script=$tmp/requeue/slurm/pretrain.sh

# The run of task $1, as the array's script names it.
run_of() { sed -n "s/^  $1) id=\([^ ]*\) .*/\1/p" "$script"; }

# Waits until task $1's run is part-way (60 episodes written), then stops it with the command
# after it, and lets Slurm start it again at once.
stop_task() {
  local task=$1 id dir start
  shift
  id=$(run_of "$task")
  [ -n "$id" ] || fail "no task $task in $script"
  dir=$tmp/requeue/runs/$id
  start=$SECONDS
  while (($( ([ -f "$dir/metrics.csv" ] && wc -l <"$dir/metrics.csv") || echo 0) < 60)); do
    ((SECONDS - start < 120)) || fail "$id did not get going in 120 s"
    [ ! -f "$dir/result.json" ] || fail "$id finished before it could be stopped"
    sleep 0.05
  done
  say "task ${pretrain}_$task ($id): $*"
  # scancel --signal delivers the signal, then may retry for a minute and more with "Job can
  # not be altered now" once the task, stopped by it, is being requeued; whether the stop took
  # effect is checked below.
  timeout 10 "$@" || true
  # Slurm holds a requeued job for two minutes (its begin time moves 120 s ahead; measured
  # here: 124 s from the requeue to the new start). Once the task is pending again, its begin
  # time is set back to now.
  start=$SECONDS
  until [ "$(squeue -h -j "${pretrain}_$task" -o %t 2>/dev/null)" = PD ]; do
    ((SECONDS - start < 60)) || fail "${pretrain}_$task is not pending after the stop: $(squeue -h -j "${pretrain}_$task")"
    sleep 0.2
  done
  scontrol update JobId="${pretrain}_$task" StartTime=now
}
# A requeue from outside: Slurm sends SIGTERM to the task's processes and requeues it.
stop_task 0 scontrol requeue "${pretrain}_0"
cargo xtask sweep status "$tmp/requeue" 2>/dev/null >"$tmp/requeue-status.out"
grep -q 'squeue lists [1-9]' "$tmp/requeue-status.out" && grep -q '^  running *[1-9]' "$tmp/requeue-status.out" ||
  fail "sweep status during the sweep: $(cat "$tmp/requeue-status.out")"
# What Slurm does before a time limit (--signal=B:USR1@...): SIGUSR1 to the task's script,
# which stops midl with a checkpoint and requeues the task itself.
stop_task 1 scancel --batch --signal=USR1 "${pretrain}_1"
wait_job "$aggregate" 400

for task in 0 1; do
  id=$(run_of "$task")
  dir=$tmp/requeue/runs/$id
  grep -q 'stopped by SIGTERM at step' "$dir/midl.log" || fail "$id was not stopped: $(cat "$dir/midl.log")"
  grep -q -- "--resume $dir" "$dir/midl.log" || fail "$id did not resume: $(cat "$dir/midl.log")"
  [ -f "$dir/result.json" ] || fail "$id has no result after its requeue: $(tail "$dir/midl.log")"
  grep '^==\|stopped by' "$dir/midl.log"
  # The same run uninterrupted, by the command line the manifest gives it.
  line=$(cargo xtask reproduce toy "${sweep[@]}" --out "$tmp/whole" --dry-run 2>/dev/null | grep -A1 "^$id " | tail -n 1)
  eval "set -- ${line#    midl }"
  say "the same run uninterrupted: midl $*"
  "$tmp/requeue/slurm/bin/midl" "$@" 2>/dev/null
  whole=$tmp/whole/runs/$id
  for f in metrics.csv visits.csv config.toml; do
    cmp -s "$dir/$f" "$whole/$f" || fail "$id: $f of the stopped run differs from the uninterrupted run's"
  done
  untimed() { grep -v '"seconds"\|"steps_per_second"' "$1/result.json"; }
  diff <(untimed "$dir") <(untimed "$whole") || fail "$id: result.json differs (timings aside)"
done
grep -q 'requeued before the time limit' "$tmp/requeue/runs/$(run_of 1)/midl.log" ||
  fail "task 1's script did not requeue itself: $(cat "$tmp"/requeue/slurm/logs/pretrain-*_1.out)"
say "both stopped runs' metrics.csv, visits.csv, config.toml and result.json equal uninterrupted runs'"

# ---- 3. a failed run is reported, and the summary is written with it marked -----------------

say "a sweep with a run that fails, submitted by its submit.sh"
cargo xtask reproduce toy --seeds 1 --paper-only --slurm --out "$tmp/failing" 2>"$tmp/failing.log" || {
  cat "$tmp/failing.log" >&2
  fail "writing the scripts failed"
}
# Task 1's run gets a config value that midl refuses.
sed -i '/^     start=(pretrain .*euclid-s0) ;;$/s/ --out / --set pretrain.steps=0 --out /' "$tmp/failing/slurm/pretrain.sh"
grep -q 'pretrain.steps=0' "$tmp/failing/slurm/pretrain.sh" || fail "could not break task 1 of $tmp/failing/slurm/pretrain.sh"
bash "$tmp/failing/slurm/submit.sh" >"$tmp/failing.out"
aggregate=$(awk '$1 == "aggregate" { print $2 }' "$tmp/failing.out")
wait_job "$aggregate" 300
grep -Eq '^\*\*1 of [0-9]+ runs left no result\*\* and are marked – below: euclid-s0\.' "$tmp/failing/summary.md" ||
  fail "the summary does not mark the failed run: $(head -8 "$tmp/failing/summary.md")"
grep -q 'euclid-s0 failed (exit status 1); the last lines of its midl.log:' "$tmp"/failing/slurm/logs/aggregate-*.out ||
  fail "the aggregation job did not report the failure: $(cat "$tmp"/failing/slurm/logs/aggregate-*.out)"
grep -q 'config key `pretrain.steps`' "$tmp"/failing/slurm/logs/aggregate-*.out || fail "the report lacks midl's error"
cargo xtask sweep status "$tmp/failing" 2>/dev/null >"$tmp/failing-status.out"
grep -q '^  failed       1$' "$tmp/failing-status.out" || fail "sweep status: $(cat "$tmp/failing-status.out")"
failing_runs=$(sed -n 's/^reproduce toy in .*: \([0-9]*\) runs$/\1/p' "$tmp/failing-status.out")
grep -Eq "^  done +$((failing_runs - 1))\$" "$tmp/failing-status.out" || fail "sweep status: $(cat "$tmp/failing-status.out")"
say "the failed run is marked in the summary, reported with its log by the aggregation job and by sweep status"
say "passed"
