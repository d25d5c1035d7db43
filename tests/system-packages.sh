#!/usr/bin/env bash
# What the tests need beyond the Python packages: Debian's Prometheus (a server, for the
# metrics test), Chromium (the viewer's browser test) and curl (a client of the refusals test),
# installed when missing. Run by
# `make test` (and so by .ci/run); a machine where they cannot be installed gets a warning,
# and those tests are skipped there.
set -euo pipefail
SUDO=""
if [ "$(id -u)" != 0 ] && command -v sudo >/dev/null; then SUDO="sudo"; fi
UPDATED=""
debian_package() {  # debian_package COMMAND PACKAGE WHAT-IS-SKIPPED-WITHOUT-IT
    command -v "$1" >/dev/null && return 0
    if ! command -v apt-get >/dev/null; then
        echo "WARNING: no apt-get to install $2: $3 will be skipped" >&2
        return 0
    fi
    if ! { { [ -n "$UPDATED" ] || $SUDO apt-get update -qq; } && UPDATED=1 \
           && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "$2" >/dev/null; }; then
        echo "WARNING: could not install Debian's $2: $3 will be skipped" >&2
    fi
}
debian_package prometheus prometheus "the Prometheus test"
debian_package chromium chromium "the viewer's browser test"
debian_package curl curl "curl's case of the refusals test"
