#!/usr/bin/env bash
# Set up StripCal on Debian 12: the apt packages that are missing (QGIS, GDAL, Xvfb...),
# a --system-site-packages venv in .venv (so it sees apt's qgis/osgeo/numpy) and the pip
# packages. Idempotent: a second run only checks. Needs root (or sudo) for apt.
set -euo pipefail
cd "$(dirname "$0")/.."
export DEBIAN_FRONTEND=noninteractive
source scripts/env.sh

APT_PACKAGES=(python3 python3-venv python3-pip python3-qgis qgis python3-gdal gdal-bin
  python3-numpy python3-scipy python3-matplotlib xvfb xauth poppler-utils ca-certificates)

need_apt=0
/usr/bin/python3 -c "import qgis.core, osgeo.gdal, numpy, scipy, matplotlib, venv, ensurepip" >/dev/null 2>&1 || need_apt=1
command -v Xvfb >/dev/null 2>&1 || need_apt=1
command -v pdftoppm >/dev/null 2>&1 || need_apt=1
if [ "$need_apt" = 1 ]; then
  SUDO=""
  [ "$(id -u)" = 0 ] || SUDO="sudo"
  echo "setup: installing apt packages: ${APT_PACKAGES[*]}"
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq --no-install-recommends "${APT_PACKAGES[@]}" >/dev/null
  # custom CA certificates (if any) for pip behind a proxy
  command -v update-ca-certificates >/dev/null 2>&1 && $SUDO update-ca-certificates >/dev/null 2>&1 || true
fi

if [ ! -x .venv/bin/python ] || ! .venv/bin/python -c "import qgis.core" >/dev/null 2>&1; then
  echo "setup: creating .venv (system site packages)"
  rm -rf .venv
  /usr/bin/python3 -m venv --system-site-packages .venv
fi
if ! .venv/bin/python -c "import laspy, lazrs, pytest_qgis, hypothesis" >/dev/null 2>&1 || \
   ! cmp -s requirements.txt .venv/.requirements.txt; then
  echo "setup: pip-installing requirements.txt into .venv"
  .venv/bin/python -m pip install -q -r requirements.txt
  cp requirements.txt .venv/.requirements.txt
fi
echo "setup: ok ($(.venv/bin/python -c 'import qgis.core as q, laspy; print("QGIS", q.Qgis.QGIS_VERSION, "laspy", laspy.__version__)'))"
