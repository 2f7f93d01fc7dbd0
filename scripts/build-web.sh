#!/usr/bin/env bash
# Builds the demo's WebAssembly package into www/pkg (what the page and its workers import).
set -euo pipefail
cd "$(dirname "$0")/.."
export PATH="$HOME/.cargo/bin:$PATH"
wasm-pack build --release --target web --out-dir ../www/pkg --no-typescript web
