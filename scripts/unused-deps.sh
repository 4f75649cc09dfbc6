#!/usr/bin/env bash
# Lists every dependency that a package declares in its Cargo.toml but never names in its Rust
# sources (src/, tests/, benches/, examples/, build.rs), and every workspace dependency that no
# package takes, and exits 1 if there is one.
# Usage: scripts/unused-deps.sh  (from anywhere in the workspace)
set -euo pipefail
cd "$(dirname "$0")/.."

# Dependencies declared to align features with the test build, never named in code (see the
# workspace Cargo.toml).
allowed=" regex regex-syntax fastrand ciborium "

status=0
for manifest in Cargo.toml */Cargo.toml; do
  dir=$(dirname "$manifest")
  # Dependency names in [dependencies], [dev-dependencies] and [build-dependencies].
  deps=$(awk '
    /^\[/ { in_deps = ($0 ~ /^\[(dev-|build-)?dependencies\]$/); next }
    in_deps && /^[A-Za-z0-9_-]+[ .=]/ { sub(/[ .=].*/, ""); print }
  ' "$manifest")
  sources=()
  for d in src tests benches examples build.rs; do
    [ -e "$dir/$d" ] && sources+=("$dir/$d")
  done
  # The root package's sources are its own folders only, not the members'.
  for dep in $deps; do
    case "$allowed" in *" $dep "*) continue ;; esac
    ident=${dep//-/_}
    if ! grep -rqE --include='*.rs' "(^|[^A-Za-z0-9_])$ident::|extern crate $ident|use $ident( |;|::)" "${sources[@]}"; then
      echo "unused dependency: $dep in $manifest"
      status=1
    fi
  done
done
# Workspace dependencies that no package takes: the declaration in [workspace.dependencies] is
# the only line naming them in any manifest.
for dep in $(awk '/^\[workspace.dependencies\]/ { f = 1; next } /^\[/ { f = 0 }
    f && /^[A-Za-z0-9_-]+[ .=]/ { sub(/[ .=].*/, ""); print }' Cargo.toml); do
  uses=$(cat Cargo.toml */Cargo.toml | grep -cE "^$dep(\.workspace| *=|\.)" || true)
  if [ "$uses" -le 1 ]; then
    echo "workspace dependency taken by no package: $dep"
    status=1
  fi
done
exit $status
