#!/usr/bin/env bash
# Build and install the ROS 2 interface packages of interfaces/ (tf2_msgs, vision_msgs: the
# subsets SCAFusion uses) into a virtual environment that holds the ros-* Jazzy wheels.
#
#   tools/build_interfaces.sh VENV [--stamp FILE]
#
# Installs the build chain of interfaces/requirements.txt into VENV, then per package runs
# cmake (ament_cmake + rosidl_default_generators) with VENV as prefix, builds the C type
# supports and the Python extension, installs them into VENV (lib/, share/, site-packages) and
# checks that the messages import and serialise. Build trees: build/interfaces/<pkg>
# (incremental). With --stamp, FILE is touched on success. Exits 3 (nothing installed) when
# cmake or a C/C++ compiler is missing; any other failure exits non-zero with cmake's error.
# Not for ROS 2 installs: there colcon uses the system tf2_msgs / vision_msgs
# (interfaces/COLCON_IGNORE).
set -euo pipefail

usage() { echo "usage: $0 VENV [--stamp FILE]" >&2; exit 2; }
[ $# -ge 1 ] || usage
VENV=$(cd "$1" && pwd)
shift
STAMP=''
while [ $# -gt 0 ]; do
  case "$1" in
    --stamp) STAMP=${2:?--stamp needs a file}; shift 2 ;;
    *) usage ;;
  esac
done
ROOT=$(cd "$(dirname "$0")/.." && pwd)
BUILD=${INTERFACES_BUILD_DIR:-$ROOT/build/interfaces}
PY=$VENV/bin/python
JOBS=${JOBS:-2}
PACKAGES=(tf2_msgs vision_msgs)

for tool in cmake cc c++; do
  if ! command -v "$tool" >/dev/null 2>&1; then
    echo "build_interfaces: '$tool' not found: tf2_msgs / vision_msgs not built (the node" \
         "then runs without TF input and without ~/output/detections)" >&2
    exit 3
  fi
done

mkdir -p "$BUILD"
start=$(date +%s)
"$PY" -m pip install -q -r "$ROOT/interfaces/requirements.txt"
for pkg in "${PACKAGES[@]}"; do
  echo "build_interfaces: $pkg"
  cmake -S "$ROOT/interfaces/$pkg" -B "$BUILD/$pkg" -Wno-dev \
    -DCMAKE_INSTALL_PREFIX="$VENV" -DCMAKE_PREFIX_PATH="$VENV" \
    -DPython3_EXECUTABLE="$PY" -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release \
    >"$BUILD.$pkg.configure.log" 2>&1 || { tail -40 "$BUILD.$pkg.configure.log" >&2; exit 1; }
  cmake --build "$BUILD/$pkg" -j "$JOBS" >"$BUILD.$pkg.build.log" 2>&1 \
    || { tail -40 "$BUILD.$pkg.build.log" >&2; exit 1; }
  cmake --install "$BUILD/$pkg" >"$BUILD.$pkg.install.log" 2>&1 \
    || { tail -40 "$BUILD.$pkg.install.log" >&2; exit 1; }
done

# The check runs in a fresh interpreter (the wheels' bootstrap sets LD_LIBRARY_PATH to VENV/lib).
(cd / && "$PY" - <<'PYEOF'
from rclpy.serialization import deserialize_message, serialize_message
from tf2_msgs.msg import TFMessage
from vision_msgs.msg import (BoundingBox3D, Detection3D, Detection3DArray, ObjectHypothesis,
                             ObjectHypothesisWithPose)
for cls in (TFMessage, Detection3DArray, Detection3D, ObjectHypothesisWithPose,
            ObjectHypothesis, BoundingBox3D):
    assert type(deserialize_message(serialize_message(cls()), cls)) is cls, cls
PYEOF
)
[ -z "$STAMP" ] || touch "$STAMP"
echo "build_interfaces: ${PACKAGES[*]} installed into $VENV in $(( $(date +%s) - start )) s"
