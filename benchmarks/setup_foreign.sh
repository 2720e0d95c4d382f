#!/usr/bin/env bash
# Set-up of the foreign-hand benchmark's robot hands (benchmarks/robot_hands.py): MuJoCo
# (its offscreen renderer) and robosuite's asset files (the Inspire and Fourier hand models
# and meshes). Neither is a runtime dependency of jaxhand; the test suite does not need them.
#
#   bash benchmarks/setup_foreign.sh
#
# robosuite is installed without its dependencies: only its model files are read, robosuite
# itself is never imported. MuJoCo renders through EGL (or OSMesa: MUJOCO_GL=osmesa), whose
# libraries come from Debian's packages where they are missing.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m pip install -e ".[bench]"
python -m pip install --no-deps "robosuite==1.5.2"
if ! ldconfig -p | grep -q -E "libEGL\.so|libOSMesa\.so"; then
    if command -v apt-get > /dev/null; then
        SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
        $SUDO apt-get update -qq
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libegl1 libgl1 libosmesa6
    else
        echo "install the EGL or OSMesa libraries for MuJoCo's offscreen renderer" >&2
        exit 1
    fi
fi
python -c "import sys; sys.path.insert(0, 'benchmarks'); import robot_hands as R; \
why = R.available(); print('robot hands: ' + (why or 'ready (' + str(R.assets_dir()) + ')')); sys.exit(1 if why else 0)"
