#!/usr/bin/env bash
# Sets up whatever this machine lacks, then runs every check of the project.
# This is the README's test command and exactly what CI runs (.ci/run).
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n==> %s\n' "$*"; }

# Every test runner's output also goes to this log, so the closing line can total them.
LOG=$(mktemp)
trap 'rm -f "$LOG"' EXIT
tests() { "$@" 2>&1 | tee -a "$LOG"; }

# wasm-bindgen-cli must match the wasm-bindgen crate pinned in web/Cargo.toml exactly.
WASM_BINDGEN_VERSION=$(sed -n 's/^wasm-bindgen = "=\([0-9.]*\)"/\1/p' web/Cargo.toml)
[ -n "$WASM_BINDGEN_VERSION" ] || { echo "web/Cargo.toml must pin wasm-bindgen = \"=X.Y.Z\"" >&2; exit 1; }
export PATH="$HOME/.cargo/bin:$PATH"

step "toolchain components and targets"
rustup component list --installed 2>/dev/null | grep -q '^rustfmt' || rustup component add rustfmt
rustup component list --installed 2>/dev/null | grep -q '^clippy' || rustup component add clippy
rustup target list --installed | grep -qx wasm32-unknown-unknown || rustup target add wasm32-unknown-unknown

step "wasm-bindgen-cli $WASM_BINDGEN_VERSION and wasm-pack"
if [ "$(wasm-bindgen --version 2>/dev/null | awk '{print $2}')" != "$WASM_BINDGEN_VERSION" ]; then
    # Not --locked: the CLI's lock file names a webpki-roots release the registry mirror lacks.
    cargo install wasm-bindgen-cli --version "$WASM_BINDGEN_VERSION"
fi
command -v wasm-pack >/dev/null || cargo install wasm-pack --locked

step "chromium, python3-venv and the browser test's npm packages"
missing=()
command -v chromium >/dev/null || missing+=(chromium)
# The Python package's tests need a virtualenv (Debian splits venv and ensurepip out).
python3 -c 'import ensurepip, venv' 2>/dev/null || missing+=(python3 python3-venv)
command -v npm >/dev/null || missing+=(nodejs npm)
if [ ${#missing[@]} -gt 0 ]; then
    SUDO=$([ "$(id -u)" = 0 ] || echo sudo)
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq "${missing[@]}"
fi
(cd tests/browser && npm ci --no-audit --no-fund --loglevel=error)

step "cargo fmt --check"
cargo fmt --all --check

step "imports: no command imports another, no two files import each other"
scripts/check-imports.sh

step "sizes: no Rust file over 800 lines, no function over 150"
scripts/check-sizes.sh

step "cargo clippy"
cargo clippy --workspace --all-targets -- -D warnings

step "cargo test"
tests cargo test --workspace

step "the agent recipe end to end at smoke size (scripts/train-agent.sh --smoke)"
rm -rf target/train-agent-smoke
scripts/train-agent.sh --smoke --out target/train-agent-smoke --export target/train-agent-smoke/export

step "the Python package: wheel (maturin), a virtualenv with gymnasium and numpy only, pytest"
VENV=target/python-venv
[ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
"$VENV/bin/pip" install -q --disable-pip-version-check maturin gymnasium numpy pytest
rm -rf target/wheels
(cd python && CARGO_TARGET_DIR=../target "../$VENV/bin/maturin" build --release -q -o ../target/wheels)
"$VENV/bin/pip" install -q --disable-pip-version-check --force-reinstall --no-deps target/wheels/dynadreamer-*.whl
# The seeding test compares an episode with `dynadreamer rollout` from the binary built above.
DYNADREAMER_BIN=target/debug/dynadreamer tests "$VENV/bin/python" -m pytest python/tests -q -p no:cacheprovider

step "release build of dynadreamer-core for wasm32"
cargo build --release -p dynadreamer-core --target wasm32-unknown-unknown

step "wasm-pack test --node web"
tests wasm-pack test --node web

step "the demo page in headless Chromium"
scripts/build-web.sh
tests node tests/browser/demo.test.mjs --screenshot target/browser/demo.png

step "the demo's modes in headless Chromium: compare, chassis editor, keyboard, replay and links"
tests node tests/browser/modes.test.mjs --out target/browser

# cargo's "test result: ok. N passed; M failed", pytest's "N passed[, M failed] in S s".
read -r passed failed < <(awk '
    /^test result:/ { p += $4; f += $6 }
    /^[0-9]+ (passed|failed)/ { for (i = 1; i < NF; i++) { if ($(i + 1) ~ /^passed/) p += $i; if ($(i + 1) ~ /^failed/) f += $i } }
    END { print p + 0, f + 0 }' "$LOG")
step "all checks passed"
echo "tests: $passed passed, $failed failed"
