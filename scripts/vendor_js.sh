#!/usr/bin/env bash
# Vendor the viewer's JavaScript dependencies (three.js, lil-gui) from the npm registry into
# src/hybridfluid/viewer/static/vendor/, so that the page works offline with no CDN and no
# build step. The vendored files are committed.
#
# Refresh: edit THREE_VERSION / LIL_GUI_VERSION below (or pass them in the environment),
# run `bash scripts/vendor_js.sh`, load the viewer, and commit static/vendor/ (VERSIONS
# records what was vendored and when). Needs node/npm and the npm registry.
set -euo pipefail

THREE_VERSION="${THREE_VERSION:-0.187.0}"
LIL_GUI_VERSION="${LIL_GUI_VERSION:-0.21.0}"

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
dest="$root/src/hybridfluid/viewer/static/vendor"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

cd "$tmp"
npm pack --silent "three@$THREE_VERSION" "lil-gui@$LIL_GUI_VERSION" >/dev/null
mkdir three lil-gui
tar -xzf "three-$THREE_VERSION.tgz" -C three --strip-components=1
tar -xzf "lil-gui-$LIL_GUI_VERSION.tgz" -C lil-gui --strip-components=1

rm -rf "$dest"
mkdir -p "$dest/three" "$dest/lil-gui"

cp three/build/three.module.js "$dest/three/"
# r16x+ splits the core into three.core.js, which three.module.js imports relatively
if [[ -f three/build/three.core.js ]]; then
    cp three/build/three.core.js "$dest/three/"
fi
cp three/LICENSE* "$dest/three/LICENSE"
# OrbitControls imports the bare specifier 'three': point it at the vendored module
sed -e "s#from 'three';#from './three.module.js';#" \
    -e 's#from "three";#from "./three.module.js";#' \
    three/examples/jsm/controls/OrbitControls.js >"$dest/three/OrbitControls.js"
if grep -qE "from ['\"]three['\"]" "$dest/three/OrbitControls.js"; then
    echo "vendor_js.sh: OrbitControls.js still imports 'three'; update the rewrite" >&2
    exit 1
fi

cp lil-gui/dist/lil-gui.esm.min.js "$dest/lil-gui/lil-gui.esm.min.js"
cp lil-gui/LICENSE* "$dest/lil-gui/LICENSE"

cat >"$dest/VERSIONS" <<VERSIONS
# Vendored by scripts/vendor_js.sh on $(date -u +%Y-%m-%d) from the npm registry.
# Refresh: change the versions in scripts/vendor_js.sh and run it again.
three $THREE_VERSION
lil-gui $LIL_GUI_VERSION
VERSIONS

echo "vendored three $THREE_VERSION and lil-gui $LIL_GUI_VERSION into $dest"
