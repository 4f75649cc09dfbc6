#!/usr/bin/env bash
# Checks that the README's run command (`cargo run -p pepper-coordinator --bin pepper`) and its
# test command (`cargo build --workspace --bins --tests`) resolve every dependency of the run
# with the same features, so the second compiles no dependency again. Lists the packages whose
# features differ and exits 1 if there is one. Reads Cargo.lock only (no build).
set -euo pipefail
cd "$(dirname "$0")/.."
run=$(mktemp)
test=$(mktemp)
trap 'rm -f "$run" "$test"' EXIT
cargo tree -q -p pepper-coordinator -e normal,build --prefix none -f '{p} [{f}]' | sort -u >"$run"
cargo tree -q --workspace -e normal,build,dev --prefix none -f '{p} [{f}]' | sort -u >"$test"
differ=$(comm -23 "$run" "$test" | sed 's/ (\*)$//' | sort -u)
if [ -n "$differ" ]; then
  echo "built with other features by the test command than by the run command:"
  echo "$differ"
  exit 1
fi
echo "the run and the test command share every dependency build"
