#!/usr/bin/env bash
# The Env's overhead over raw MuJoCo stepping, per domain, measured in alternating rounds: each
# round runs the `<domain>_env` and `<domain>_raw` cases of midl-envs' `envs` bench in separate
# processes (the order flipped every round), and the script prints each round's Env/raw ratio
# and their median. One run of `cargo xtask bench envs` is too noisy on a shared machine to
# resolve 5%. Needs `cargo xtask setup-mujoco` first.
#
#   scripts/envs-overhead.sh [ROUNDS]      (default 8; about 80 s a round)
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-8}
bench=$(cargo bench -p midl-envs --features mujoco --bench envs --no-run --message-format=json 2>/dev/null |
    python3 -c 'import json,sys
for l in sys.stdin:
    m = json.loads(l)
    if m.get("reason") == "compiler-artifact" and m["target"]["name"] == "envs" and m.get("executable"):
        print(m["executable"])')
export MIDL_DM_CONTROL_DIR="$PWD/.mujoco/dm_control" LD_LIBRARY_PATH="$PWD/.mujoco/lib"
out=$(mktemp)
trap 'rm -f "$out"' EXIT
for r in $(seq 1 "$rounds"); do
    for d in walker quadruped jaco humanoid swimmer; do
        if (( r % 2 )); then order="env raw"; else order="raw env"; fi
        for c in $order; do
            "$bench" --bench "^envs/${d}_${c}\$" --warm-up-time 0.5 --measurement-time 2 --noplot 2>&1 |
                awk -v r="$r" -v n="${d}_${c}" '/time:/ && !done { print r, n, $5; done = 1 }' >> "$out"
        done
    done
done
python3 - "$out" <<'PY'
import collections, statistics, sys
t = collections.defaultdict(dict)
for line in open(sys.argv[1]):
    r, case, ms = line.split()
    t[case][int(r)] = float(ms)
for d in ["walker", "quadruped", "jaco", "humanoid", "swimmer"]:
    env, raw = t[d + "_env"], t[d + "_raw"]
    ratios = [env[r] / raw[r] for r in sorted(set(env) & set(raw))]
    print(f"{d:10} Env/raw per round: {' '.join(f'{x:.2f}' for x in ratios)}  median {statistics.median(ratios):.3f}")
PY
