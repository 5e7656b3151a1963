# The Python test environment: a virtual environment in target/venv made
# with the machine's python3, holding the PyPI packages the tests need
# (scripts/components/requirements.txt). Exports MACACC_PYTHON.
venv=target/venv
req=scripts/components/requirements.txt
if ! command -v python3 >/dev/null; then
  echo "python3 is missing: install it (apt-get install -y python3 python3-venv)" >&2
  exit 1
fi
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv" || {
    # Debian's python3 needs its venv package.
    apt-get update -qq && apt-get install -y -qq python3-venv && python3 -m venv "$venv"
  }
fi
# Reinstall only when the requirements changed since the last install.
stamp="$venv/.requirements.sha"
want=$(sha256sum "$req" | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  "$venv/bin/python" -m pip install -q --upgrade pip
  # torch's CPU build (~200 MB) from PyTorch's CPU wheel index when this
  # machine reaches it; otherwise `-r` below takes PyPI's build, which
  # brings CUDA's libraries (~3 GB, about 2 min to fetch and unpack).
  torch_pin=$(grep -E '^torch==' "$req" || true)
  if [ -n "$torch_pin" ] && ! "$venv/bin/python" -c 'import torch' 2>/dev/null; then
    "$venv/bin/python" -m pip install -q --timeout 20 --retries 1 \
      --index-url https://download.pytorch.org/whl/cpu "$torch_pin" ||
      echo "10-python.sh: PyTorch's CPU wheel index is unreachable; torch comes from PyPI" >&2
  fi
  if grep -qv '^\s*\(#\|$\)' "$req"; then
    "$venv/bin/python" -m pip install -q -r "$req"
  fi
  echo "$want" >"$stamp"
fi
MACACC_PYTHON="$PWD/$venv/bin/python"
export MACACC_PYTHON
