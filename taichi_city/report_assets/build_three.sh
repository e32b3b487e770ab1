#!/usr/bin/env bash
# Rebuild three.bundle.min.js: the parts of three.js the report uses (three_entry.js), bundled and minified
# by esbuild into one classic script that defines the global THREE. Needs node and npm (the npm registry).
set -euo pipefail
THREE_VERSION=0.187.0
ESBUILD_VERSION=0.28.2
here="$(cd "$(dirname "$0")" && pwd)"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cd "$work"
npm init -y >/dev/null
npm install --no-audit --no-fund "three@$THREE_VERSION" "esbuild@$ESBUILD_VERSION" >/dev/null
cp "$here/three_entry.js" entry.js
npx esbuild entry.js --bundle --minify --format=iife --global-name=THREE --legal-comments=none \
    --target=es2020 --outfile=bundle.js
{
  echo "/* three.js r$(cut -d. -f2 <<< "$THREE_VERSION") (npm three@$THREE_VERSION), MIT licence, (c) 2010-2026 three.js authors:"
  echo "   see LICENSE.three. Parts listed in three_entry.js, bundled by build_three.sh (esbuild $ESBUILD_VERSION). */"
  cat bundle.js
} > "$here/three.bundle.min.js"
cp node_modules/three/LICENSE "$here/LICENSE.three"
echo "wrote $here/three.bundle.min.js ($(wc -c < "$here/three.bundle.min.js") bytes)"
