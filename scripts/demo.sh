#!/usr/bin/env bash
# The main job of README.md: installs what it needs, then plays the bundled sample bag through verifier_node with
# the shipped decision model and prints the selected transforms, their confidences and their error against ground
# truth. Extra arguments go to the `demo` entry point (see `demo --help`): `scripts/demo.sh --outdoor` plays the
# LiDAR loop-closure sample with the outdoor preset instead of the indoor RGB-D one.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$root/scripts/bootstrap.sh"
cd "$root"
# The demo's DDS traffic stays on this machine.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
exec demo "$@"
