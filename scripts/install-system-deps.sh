#!/bin/sh
# Debian/Ubuntu packages the cell needs outside the Python venv:
#   gir1.2-aravis-0.8, libaravis-0.8-0  Aravis (GigE Vision) library and its introspection data
#   aravis-tools-cli                    arv-tool-0.8, for commissioning cameras by hand
#   libgirepository1.0-dev, libcairo2-dev, gcc, pkg-config
#                                       to build PyGObject (and pycairo) from source in the venv
#   chromium                            headless browser: the tests open `cell recipe qualify --html` pages in it
#   chromium-driver                     the browser tests of the web HMI (selenium drives the system Chromium)
#   mbpoll                              an outside Modbus TCP client: the PackTags register map test
#   postgresql                          initdb/pg_ctl: the tests start a throwaway PostgreSQL server of their own
#   mosquitto, mosquitto-clients        an MQTT broker and its command-line clients: the tests start a throwaway broker
#                                       and read the Sparkplug B telemetry from it
#   strace, systemd                     the tests trace a served cell and hold its system calls against the
#                                       service unit's filters (systemd-analyze)
# Idempotent: installs only what is missing, runs `apt-get update` only then, exits 0 when all is present.
# Runs as root, or through sudo when that is available.
set -eu

PACKAGES="gir1.2-aravis-0.8 libaravis-0.8-0 aravis-tools-cli libcairo2-dev libgirepository1.0-dev gcc pkg-config chromium chromium-driver mbpoll postgresql mosquitto mosquitto-clients strace systemd"

if ! command -v dpkg-query >/dev/null 2>&1 || ! command -v apt-get >/dev/null 2>&1; then
    echo "install-system-deps: this script needs a Debian-based system (dpkg-query and apt-get)." >&2
    echo "install-system-deps: install by other means: $PACKAGES" >&2
    exit 1
fi

missing=""
for pkg in $PACKAGES; do
    status=$(dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null || true)
    [ "$status" = "install ok installed" ] || missing="$missing $pkg"
done
# Node.js and npm run the tests' clients of other stacks (node-opcua, MQTT.js with Tahu's Sparkplug
# decoder); a machine that has them from elsewhere (e.g. NodeSource) keeps its own
command -v npm >/dev/null 2>&1 || missing="$missing nodejs npm"

if [ -z "$missing" ]; then
    echo "install-system-deps: all $(echo $PACKAGES | wc -w) Debian packages present"
    exit 0
fi

if [ "$(id -u)" -eq 0 ]; then
    SUDO=""
elif command -v sudo >/dev/null 2>&1; then
    SUDO="sudo"
else
    echo "install-system-deps: missing:$missing" >&2
    echo "install-system-deps: not root and sudo is not available; run as root: apt-get install -y --no-install-recommends$missing" >&2
    exit 1
fi

echo "install-system-deps: missing:$missing"
echo "install-system-deps: running ${SUDO:+$SUDO }apt-get update"
$SUDO apt-get update
echo "install-system-deps: running ${SUDO:+$SUDO }apt-get install -y --no-install-recommends$missing"
# shellcheck disable=SC2086 # word splitting of the package list is intended
$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends $missing
echo "install-system-deps: done"
