#!/usr/bin/env bash
# Fails when a Rust source file (library, binary or test) is over 800 lines, or a function in one
# is over 150 lines, counted from its `fn` line to its closing brace.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 - "$@" <<'PY'
import pathlib, re, sys
MAX_FILE, MAX_FN = 800, 150
FN = re.compile(r"^\s*(pub(\([a-z:]+\))?\s+)?((const|async|unsafe|extern \"C\")\s+)*fn\s+([A-Za-z_0-9]+)")
def strip(line):
    """The line without string literals and `//` comments, so their braces do not count."""
    line = re.sub(r"'(\\.|[^\\'])'", "''", line)
    line = re.sub(r'"(\\.|[^"\\])*"', '""', line)
    return line.split("//", 1)[0]
bad = []
roots = ["core", "native-train", "web", "tests"]
for p in sorted(q for r in roots for q in pathlib.Path(r).rglob("*.rs") if "target" not in q.parts):
    lines = p.read_text().splitlines()
    if len(lines) > MAX_FILE:
        bad.append(f"{p}: {len(lines)} lines (at most {MAX_FILE})")
    i = 0
    while i < len(lines):
        m = FN.match(lines[i])
        if not m:
            i += 1
            continue
        depth, opened, j = 0, False, i
        while j < len(lines):
            code = strip(lines[j])
            if not opened and ";" in code and "{" not in code:
                break  # a declaration without a body (trait method)
            depth += code.count("{") - code.count("}")
            opened = opened or "{" in code
            if opened and depth <= 0:
                break
            j += 1
        length = j - i + 1
        if opened and length > MAX_FN:
            bad.append(f"{p}:{i + 1}: fn {m.group(5)} is {length} lines (at most {MAX_FN})")
        i += 1
for b in bad:
    print(b)
if bad:
    sys.exit(f"check-sizes: {len(bad)} file(s) or function(s) too long")
PY
