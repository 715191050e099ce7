#!/usr/bin/env bash
# The steps of github-actions-mocap.yml, run here (tests/test_testing_ci.py runs this script):
#   ci_recipe.sh WORKDIR [PORT]   (mocapstream and pytest installed; PORT default 7003)
# Exit status 0 when every step passes.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
work="$1"
port="${2:-7003}"
mkdir -p "$work"
cp -r "$here/user_project/tests" "$work/"
cd "$work"

# Make the capture the tests need (2 performers, 120 Hz, 3 Lost bursts each)
mocapstream synth --seconds 1 --rate 120 --performers 2 --lost-bursts 3 --seed 1 \
  --out take.mcap --overwrite

# Python tests (the mocap_replay fixture)
python -m pytest -q -p no:cacheprovider tests

# Any other program, against the CLI replay in the background (TCP)
mocapstream replay take.mcap --tcp-listen "127.0.0.1:$port" --wait-clients 1 --quiet &
replay=$!
trap 'kill "$replay" 2>/dev/null || true' EXIT
mocapstream listen --tcp "127.0.0.1:$port" --frames 240 --json > received.json
wait "$replay"
trap - EXIT
python - <<'PY'
import json
lines = [json.loads(line) for line in open("received.json")]
summary = lines[-1]
assert summary["frames"] == 240, summary["frames"]
print(f"ci_recipe: received {summary['frames']} frames, gaps {summary['gaps']}")
PY
