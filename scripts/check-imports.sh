#!/usr/bin/env bash
# Fails when a command file of native-train/src imports another command file, or when files of
# native-train/src or core/src import each other in a circle of any length. farm-studio
# (`look`) draws the whole picture; this is the part CI keeps true.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 - <<'PY'
import pathlib, re, sys
bad = []
def code(p):
    """The file's text without comment lines (doc links are not imports)."""
    return "\n".join(l for l in p.read_text().splitlines() if not l.lstrip().startswith("//"))
src = pathlib.Path("native-train/src")
commands = {p.stem for p in src.glob("*_cmd.rs")}
for p in sorted(src.glob("*.rs")):
    if p.stem == "main":
        continue
    used = set(re.findall(r"crate::([a-z_]+)", code(p)))
    if p.stem in commands:
        for m in sorted(used & commands - {p.stem}):
            bad.append(f"{p}: a command imports the command module `{m}`")
def module_of(path, root, crate):
    rel = path.relative_to(root).with_suffix("")
    parts = [x for x in rel.parts if x not in ("mod", "lib")]
    return "::".join([crate] + parts)
def edges(root, crate):
    files = {module_of(p, root, crate): p for p in root.rglob("*.rs")}
    out = {}
    for name, p in files.items():
        text = code(p)
        deps = set()
        for m in re.findall(r"crate((?:::[a-z_0-9]+)+)", text):
            parts = m.strip(":").split("::")
            for k in range(len(parts), 0, -1):
                cand = "::".join([crate] + parts[:k])
                if cand in files:
                    deps.add(cand); break
        parent = name.rsplit("::", 1)[0]
        for m in re.findall(r"super((?:::[a-z_0-9]+)+)", text):
            parts = m.strip(":").split("::")
            base = parent if not p.name == "mod.rs" else name.rsplit("::", 1)[0]
            for k in range(len(parts), 0, -1):
                cand = "::".join([base] + parts[:k])
                if cand in files:
                    deps.add(cand); break
        out[name] = deps - {name}
    return out, files
def circles(g):
    """Strongly connected components of more than one file (Tarjan), each sorted."""
    index, low, stack, on, found = {}, {}, [], set(), []
    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v); on.add(v)
        for w in sorted(g.get(v, ())):
            if w not in index:
                visit(w); low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            part = []
            while True:
                w = stack.pop(); on.discard(w); part.append(w)
                if w == v:
                    break
            if len(part) > 1:
                found.append(sorted(part))
    for v in sorted(g):
        if v not in index:
            visit(v)
    return found
for root, crate in [(pathlib.Path("core/src"), "crate"), (src, "crate")]:
    g, files = edges(root, crate)
    for part in circles(g):
        bad.append("an import circle: " + " -> ".join(str(files[m]) for m in part))
if bad:
    print("\n".join(bad)); sys.exit(1)
print("imports: no command imports another, no import circle among the files of core/src or native-train/src")
PY
