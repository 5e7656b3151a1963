# SUMO for the traffic-signal (ATSC) tests: Debian's `sumo` package (SUMO
# 1.15 on bookworm: sumo, netconvert, the data files in /usr/share/sumo),
# installed when `sumo` or `netconvert` is missing. Exports SUMO_HOME.
if ! command -v sumo >/dev/null || ! command -v netconvert >/dev/null; then
  if [ "$(id -u)" != 0 ]; then
    echo "sumo/netconvert are missing and this is not root: install them with" \
      "'apt-get install -y --no-install-recommends sumo'" >&2
    exit 1
  fi
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends sumo
fi
if [ -z "${SUMO_HOME:-}" ] && [ -d /usr/share/sumo ]; then
  SUMO_HOME=/usr/share/sumo
  export SUMO_HOME
fi
sumo --version | sed -n 1p
