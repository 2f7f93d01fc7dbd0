#!/usr/bin/env bash
# Tokenizer speed in node (wasm32 + simd128): candle's built-in kernels against the gemm ones,
# for the `cpu` preset's 64 × 64 tokenizer. Usage: scripts/bench-wasm.sh [batch] [reps]
set -euo pipefail
cd "$(dirname "$0")/.."
export PATH="$HOME/.cargo/bin:$PATH"
OUT=target/wasm-bench
wasm-pack build --release --target nodejs --out-dir "../$OUT" web >/dev/null 2>&1 ||
    wasm-pack build --release --target nodejs --out-dir "../$OUT" web
node -e "console.log(require('./$OUT/dynadreamer_web.js').tokenizerSpeed(${1:-16}, ${2:-5}))"
