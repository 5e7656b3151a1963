#!/usr/bin/env bash
# The project's test command (README "Set-up"): make every component the
# tests need present, run the Rust tests, then the Python tests.
#
# Each file in scripts/components/ is sourced in name order. A component
# script installs what is missing (as root: apt-get / pip in a venv it
# makes), starts what it needs, exports what the tests read (e.g.
# MACACC_PYTHON), and registers how to stop what it started with
# `on_exit "command"`. Under CI=true a test whose component is missing
# fails instead of skipping, so a component script must not hide failures.
set -euo pipefail
cd "$(dirname "$0")/.."

_on_exit=()
on_exit() { _on_exit+=("$1"); }
_cleanup() {
  local i
  for ((i = ${#_on_exit[@]} - 1; i >= 0; i--)); do
    eval "${_on_exit[$i]}" || true
  done
}
trap _cleanup EXIT

for c in scripts/components/*.sh; do
  [ -e "$c" ] || continue
  echo "== component ${c##*/}"
  # shellcheck source=/dev/null
  . "$c"
done

cargo --version
cargo test --release --locked

if [ -d python/tests ] && [ -n "${MACACC_PYTHON:-}" ]; then
  echo "== python tests"
  "$MACACC_PYTHON" -m pytest -q python/tests
fi
