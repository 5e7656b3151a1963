# The `macacc` Python package (python/, built by maturin in release mode)
# installed into the test venv of 10-python.sh, for python/tests.
#
# It builds into the repository's target/ so the Rust library and its
# dependencies compiled here are the ones `cargo test --release` reuses,
# and it reinstalls only when the sources it is built from changed since
# the last install (a stamp in the venv).
if [ -z "${MACACC_PYTHON:-}" ]; then
  echo "40-python-package.sh needs MACACC_PYTHON (scripts/components/10-python.sh)" >&2
  exit 1
fi
_pkg_stamp="$(dirname "$MACACC_PYTHON")/../.macacc-package.sha"
_pkg_want=$(
  find python/Cargo.toml python/Cargo.lock python/pyproject.toml python/src python/macacc \
    Cargo.toml Cargo.lock src -type f ! -name '*.pyc' -print0 |
    sort -z | xargs -0 sha256sum | sha256sum | cut -d' ' -f1
)
if [ "$(cat "$_pkg_stamp" 2>/dev/null)" != "$_pkg_want" ] ||
  ! "$MACACC_PYTHON" -c 'import macacc' 2>/dev/null; then
  _pkg_start=$SECONDS
  # maturin (from requirements.txt) must be on PATH for the build hooks.
  PATH="$(dirname "$MACACC_PYTHON"):$PATH" CARGO_TARGET_DIR="$PWD/target" \
    "$MACACC_PYTHON" -m pip install -q --no-build-isolation --force-reinstall --no-deps ./python
  echo "$_pkg_want" >"$_pkg_stamp"
  echo "built and installed the macacc Python package in $((SECONDS - _pkg_start)) s"
fi
unset _pkg_stamp _pkg_want _pkg_start
