#!/usr/bin/env bash
# By hand, not in CI: installs iceoryx2's own command line (`iox2`) at the iceoryx2 version this
# workspace locks, starts a short `haptics run`, and lists its services and nodes with it, from
# the report directory (where the launcher wrote config/iceoryx2.toml with the run's prefix).
#
#   scripts/check-iox2-cli.sh            # installs into target/iox2-cli (kept for the next time)
#   IOX2_ROOT=/some/dir scripts/check-iox2-cli.sh
set -euo pipefail
cd "$(dirname "$0")/.."
version=$(awk '/^name = "iceoryx2"$/ { getline; gsub(/version = |"/, ""); print; exit }' Cargo.lock)
[ -n "$version" ] || { echo "no iceoryx2 in Cargo.lock" >&2; exit 1; }
root=${IOX2_ROOT:-$PWD/target/iox2-cli}
if [ ! -x "$root/bin/iox2" ]; then
    echo "installing iceoryx2-cli $version into $root"
    cargo install iceoryx2-cli --version "$version" --locked --root "$root"
fi
export PATH="$root/bin:$PATH"
cargo build --release --workspace --bins
report=$(mktemp -d /tmp/haptics-iox2-check.XXXXXX)
instance="iox2check$$"
target/release/haptics run --instance "$instance" --report "$report" --duration 6 &
run_pid=$!
trap 'kill "$run_pid" 2>/dev/null || true' EXIT
cd "$report"
# Wait (bounded) until the run's services exist, instead of guessing how long the start takes.
for _ in $(seq 120); do
    iox2 service list 2>/dev/null | grep -q 'haptics/force/command' && break
    sleep 0.25
done
echo "--- iox2 service list (from $report, prefix hx_${instance}_)"
iox2 service list
echo "--- iox2 node list"
iox2 node list
cd - >/dev/null
wait "$run_pid"
trap - EXIT
echo "ok: iox2 saw the run's services and nodes"
