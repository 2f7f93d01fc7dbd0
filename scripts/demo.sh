#!/usr/bin/env bash
# Builds the wasm package and serves www/ on http://127.0.0.1:${1:-8080}/ (Ctrl-C stops).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/build-web.sh
exec node scripts/serve.mjs "${1:-8080}"
