#!/usr/bin/env bash
# The test command of README.md: installs what it needs, then runs the whole test suite on CPU.
# Extra arguments go to pytest (e.g. scripts/test.sh -k svc).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$root/scripts/bootstrap.sh"
cd "$root"
# DDS traffic of the tests stays on this machine, in a domain of its own (ROS.md: DDS between processes).
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( (RANDOM % 100) + 100 ))}"
exec python -m pytest test "$@"
