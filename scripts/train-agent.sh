#!/usr/bin/env bash
# The agent recipe end to end: demonstrations, world-model pretraining with behaviour cloning,
# online training (all three inside `dynadreamer train`, `run.demonstrations` of the preset),
# the paper's evaluation (S1, S2, S3) and, with --export, the demo's weights.
#
#   scripts/train-agent.sh [--smoke] [--out DIR] [--variant dynadreamer|storm|vd-storm|no-modulation]
#                          [--scenario urban|highway] [--episodes N] [--export DIR]
#                          [--set KEY=VALUE]...
#
# The `cpu` preset (about 3 hours on 2 cores) uses the pretrained identifier
# results/egodyn/scaled-pool/scaled; --smoke is the `smoke` preset with the same recipe at toy sizes
# (seconds; CI runs it). Run again with the same --out to resume a killed run from its last
# checkpoint; a finished run goes straight on to evaluation.
set -euo pipefail
cd "$(dirname "$0")/.."

smoke=0
out=""
variant=dynadreamer
scenario=urban
episodes=""
export_dir=""
sets=()
while [ $# -gt 0 ]; do
    case "$1" in
        --smoke) smoke=1 ;;
        --out) out="$2"; shift ;;
        --variant) variant="$2"; shift ;;
        --scenario) scenario="$2"; shift ;;
        --episodes) episodes="$2"; shift ;;
        --export) export_dir="$2"; shift ;;
        --set) sets+=(--set "$2"); shift ;;
        -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
        *) echo "train-agent.sh: unknown argument \`$1\` (see --help)" >&2; exit 2 ;;
    esac
    shift
done
case "$variant" in dynadreamer|storm|vd-storm|no-modulation) ;; *) echo "train-agent.sh: --variant must be dynadreamer, storm, vd-storm or no-modulation" >&2; exit 2 ;; esac
case "$scenario" in urban|highway) ;; *) echo "train-agent.sh: --scenario must be urban or highway" >&2; exit 2 ;; esac

if [ "$smoke" = 1 ]; then
    out=${out:-target/train-agent-smoke}
    episodes=${episodes:-2}
    # The smoke identifier is trained online (the committed one has the cpu preset's sizes).
    recipe=(--preset smoke
        --set run.env_steps=700
        --set run.demonstrations.steps=100
        --set run.demonstrations.noise=0.3
        --set run.demonstrations.pretrain_updates=20
        --set run.demonstrations.cloning_weight=1.0
        --set run.demonstrations.cloning_decay_updates=8)
    cargo build --quiet -p dynadreamer-train --bin dynadreamer
    bin=target/debug/dynadreamer
else
    out=${out:-runs/agent-$variant-$scenario}
    episodes=${episodes:-100}
    recipe=(--preset cpu
        --set run.pretrained_egodyn=results/egodyn/scaled-pool/scaled
        --set run.vehicles=\"scaled-pool\")
    cargo build --quiet --release -p dynadreamer-train --bin dynadreamer
    bin=target/release/dynadreamer
fi

echo "==> train $variant on $scenario into $out"
"$bin" train "${recipe[@]}" \
    --set "wm.variant=\"$variant\"" --set "run.scenario=\"$scenario\"" "${sets[@]}" \
    --out "$out" --resume

echo "==> evaluate $out ($episodes episodes per condition)"
"$bin" eval --run "$out" --episodes "$episodes"

if [ -n "$export_dir" ]; then
    echo "==> export $out to $export_dir"
    "$bin" export --run "$out" --out "$export_dir" --half --q8
fi
echo "==> done: $out/eval.json"
