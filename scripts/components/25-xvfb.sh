# A virtual X display for the sumo-gui replay test (tests/atsc_gui.rs):
# Debian's `xvfb` (the Xvfb server; xauth for `xvfb-run`), installed when
# Xvfb is missing. sumo-gui itself comes with Debian's `sumo` package
# (20-sumo.sh), reinstalled here only if that left it out. The test starts
# its own Xvfb on a free display (-displayfd) and stops it, so nothing is
# left running. Exports MACACC_XVFB (the server's path).
need=()
command -v Xvfb >/dev/null || need+=(xvfb)
command -v xauth >/dev/null || need+=(xauth)
command -v sumo-gui >/dev/null || need+=(sumo)
if [ "${#need[@]}" -gt 0 ]; then
  if [ "$(id -u)" != 0 ]; then
    echo "${need[*]} missing and this is not root: install with" \
      "'apt-get install -y --no-install-recommends ${need[*]}'" >&2
    exit 1
  fi
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}"
fi
MACACC_XVFB="$(command -v Xvfb)"
export MACACC_XVFB
echo "Xvfb: $MACACC_XVFB; sumo-gui: $(command -v sumo-gui)"
