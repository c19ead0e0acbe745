#!/usr/bin/env bash
# The demo (`make demo` runs it after `make setup` and sourcing scripts/env.sh): replay the sample bag in bags/
# through lidar_node -> fusion_node -> evaluator_node once with BTH and once without LiDAR, print 1PE/2PE/MAE of
# both, write PNG panels (events, LiDAR hints, baseline, BTH, ground truth) under out/panels/.
# Arguments are passed on to scripts/demo.py (--bag PATH, --out DIR, --timeout S).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${AMENT_PREFIX_PATH:-}" ] || ! python -c "import rclpy" 2>/dev/null; then
  . scripts/env.sh
fi
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
exec python scripts/demo.py "$@"
