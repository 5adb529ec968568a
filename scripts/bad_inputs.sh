#!/usr/bin/env bash
# The reliability table (issue 32): each bad input or fault a careful user
# tried, run against the built binary in a scratch folder, printed as one
# markdown row: the case, the exit code, the first line egossl printed to
# stderr, and what the case must leave intact (checked here, "ok" or FAIL).
#   scripts/bad_inputs.sh [BIN]      (default target/release/egossl; ~2 min)
# The same cases are asserted in the test suite (tests/cli_inputs.rs,
# tests/train.rs, tests/data.rs, tests/models.rs, tests/study.rs).
set -uo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bin="$(realpath "${1:-$repo/target/release/egossl}")"
scratch="$(mktemp -d)"
trap 'rm -rf "$scratch"' EXIT
cd "$scratch"
export EGOSSL_PROGRESS_SECS=3600
unset RUST_BACKTRACE

echo "| case | exit | first line | intact |"
echo "|---|---|---|---|"
row() {  # row CASE CHECK -- ARGS...: run egossl ARGS, then CHECK (a shell test) for what must be intact
  local case="$1" check="$2"; shift 3
  "$bin" "$@" > out.txt 2> err.txt
  local code=$?
  # The error's first line, and its first cause when it has one.
  local first; first="$(grep -v -e '^\s*$' -e '^Caused by:' -e "^For more information" err.txt | head -2 | sed 's/^ *0: //' | paste -sd ' ' | cut -c1-220 | sed 's/|/\\|/g')"
  [ -z "$first" ] && first="(stdout) $(head -1 out.txt | cut -c1-150 | sed 's/|/\\|/g')"
  local intact="—"
  if [ -n "$check" ]; then if eval "$check"; then intact=ok; else intact=FAIL; fi; fi
  echo "| $case | $code | $first | $intact |"
}

# A small dataset and a finished two-step run to be careless with.
"$bin" synth --out raw --videos 3 --seconds 12 --fps 10 > /dev/null 2>&1
"$bin" prepare --raw raw --out data --short-side 64 > /dev/null 2>&1
recipe="$repo/recipes/demo_dino.toml"
set_data=(--set "data.manifest=\"$scratch/data/manifest.jsonl\"" --set "run.output_dir=\"$scratch/runs\"" --set run.max_steps=2 --set data.workers=1 --set data.batch_size=2)
"$bin" train "$recipe" "${set_data[@]}" --set 'run.name="a"' > /dev/null 2>&1
"$bin" export runs/a --out enc > /dev/null 2>&1
# Every file's bytes but the owner lock's (rewritten by whoever holds the folder).
sum() { find "$1" -type f ! -name .egossl.lock -exec sha256sum {} + 2>/dev/null | sort | sha256sum; }
run_sum="$(sum runs/a)"; enc_sum="$(sum enc)"

"$bin" train "$recipe" "${set_data[@]}" --set 'run.name="a"' --resume runs/a --set run.max_steps=200 > first.txt 2>&1 &
first=$!
sleep 3  # the first trainer owns runs/a by now
row "a second trainer on a run another one is training" '' -- train "$recipe" "${set_data[@]}" --set 'run.name="a"' --resume runs/a --set run.max_steps=200
wait $first; first_code=$?
echo "| (the first trainer, which went on) | $first_code | (last line) $(tail -1 first.txt | cut -c1-150 | sed 's/|/\\|/g') | — |"
run_sum="$(sum runs/a)"
row "train --resume RUN with another model.arch" '[ "$(sum runs/a)" = "$run_sum" ]' -- train "$recipe" "${set_data[@]}" --set 'run.name="a"' --set model.arch=\"vit_small\" --resume runs/a
row "train onto a run with checkpoints, no --resume/--overwrite" '[ "$(sum runs/a)" = "$run_sum" ]' -- train "$recipe" "${set_data[@]}" --set 'run.name="a"'
row "export onto an existing encoder folder" '[ "$(sum enc)" = "$enc_sum" ]' -- export runs/a --out enc
echo notes > notes.txt
row "export --out a regular file" '[ "$(cat notes.txt)" = notes ] && [ ! -e .notes.txt.old ]' -- export runs/a --out notes.txt
EGOSSL_FAULT=replace "$bin" export runs/a --out enc --overwrite > /dev/null 2>&1
row "export after a kill inside the folder replacement" '[ -f enc/config.json ] && ! ls -a | grep -q "enc\..*tmp"' -- export runs/a --out enc --overwrite
cp runs/a/ckpt/latest.json latest.json.kept
python3 -c 'import json, sys; p = json.load(open(sys.argv[1])); p["dir"] = "../../../elsewhere/step-00000200"; json.dump(p, open(sys.argv[2], "w"))' latest.json.kept runs/a/ckpt/latest.json
row "latest.json pointing outside the run (export reads the run)" '[ -f enc_latest/config.json ]' -- export runs/a --out enc_latest
cp latest.json.kept runs/a/ckpt/latest.json
python3 - "$scratch/data/manifest.jsonl" <<'EOF'
import json, sys
lines = [json.loads(l) for l in open(sys.argv[1])]
big = dict(lines[0], frames=10**12)
out = dict(lines[0], clip="../../../etc/passwd")
open(sys.argv[1] + ".big", "w").write(json.dumps(big) + "\n")
open(sys.argv[1] + ".out", "w").write(json.dumps(out) + "\n")
EOF
row "manifest frames 10^12 (data inspect)" '' -- data inspect data/manifest.jsonl.big
row "manifest frames 10^12 (train)" '' -- train "$recipe" --set "data.manifest=\"$scratch/data/manifest.jsonl.big\"" --set "run.output_dir=\"$scratch/runs\"" --set 'run.name="big"'
row "manifest clip path ../ outside the dataset" '' -- data inspect data/manifest.jsonl.out
row "objective.local_crops=100000" '' -- recipe check "$recipe" "${set_data[@]}" --set objective.local_crops=100000
row "probe --zoom nan" '' -- probe runs/a --zoom nan
row "synth --seconds nan" '[ ! -e s1 ]' -- synth --out s1 --seconds nan
row "synth --seconds 1e9" '[ ! -e s2 ]' -- synth --out s2 --seconds 1e9
row "prepare --short-side 100000" '[ ! -e p1 ]' -- prepare --raw raw --out p1 --short-side 100000
row "prepare --fps 100000" '[ ! -e p2 ]' -- prepare --raw raw --out p2 --fps 100000
row "embed --fps 1e300" '[ ! -e e.safetensors ]' -- embed enc --video raw/v2/full_scale/x.mp4 --fps 1e300 --out e.safetensors
row "attention --threshold nan" '' -- attention enc --view left --threshold nan --out a.png
row "attention --threshold 2" '' -- attention enc --view left --threshold 2 --out a.png
row "segscore --threshold 0" '' -- segscore enc --kitchen --threshold 0
row "bench step --steps 0" '' -- bench step "$recipe" --steps 0
row "embed --device cuda without a GPU" '[ ! -e e.safetensors ]' -- embed enc --images raw --out e.safetensors --device cuda
EGOSSL_DIST_TIMEOUT_SEC=abc WORLD_SIZE=2 RANK=1 LOCAL_RANK=1 MASTER_ADDR=127.0.0.1 MASTER_PORT=1 \
  row "EGOSSL_DIST_TIMEOUT_SEC=abc" '' -- train "$recipe" "${set_data[@]}" --set 'run.name="dist"'
mkdir -p elsewhere
raw_bytes="$(printf 'raw\xff\xfe')"; cp -r raw "$raw_bytes"
row "a non-UTF-8 byte in the prepare path" '[ -f "p5/manifest.jsonl" ]' -- prepare --raw "$raw_bytes" --out p5 --short-side 64
printf '[study]\nname = "s"\ndevice = "cuda"\n\n[data]\nmanifest = "m.jsonl"\n\n[[encoder]]\nname = "blind"\ncontrol = "blind"\n\n[eval]\nprotocol = "quick"\n' > cuda.toml
row "study.device = \"cuda\" without a GPU" '[ ! -e studies/s/eval ]' -- study cuda.toml --only eval
rm -rf p4 && mkdir p4 && ln -s "$scratch/elsewhere" p4/clips
row "prepare with OUT/clips a symlink" '[ -z "$(ls elsewhere)" ]' -- prepare --raw raw --out p4
row "import an MAE checkpoint as R3M" '[ ! -e imp ]' -- import r3m enc/model.safetensors --out imp
enc_sum="$(sum enc)"
row "import onto an existing folder" '[ "$(sum enc)" = "$enc_sum" ]' -- import dino enc/model.safetensors --out enc

# Round three (issue 50): one case per class.
raw_sum="$(sum raw)"
row "synth --width 0" '[ ! -e s3 ]' -- synth --out s3 --width 0
row "synth --out onto an existing dataset" '[ "$(sum raw)" = "$raw_sum" ]' -- synth --out raw --videos 1 --seconds 2
echo notes > notes.txt
row "eval --out onto a regular file" '[ "$(cat notes.txt)" = notes ]' -- eval --controls state --bc-steps 10 --out notes.txt
row "eval --seeds 2^64-1" '[ ! -e e2 ]' -- eval --controls state --seeds 18446744073709551615 --out e2
row "eval --bc-steps 10^9" '[ ! -e e2 ]' -- eval --controls state --bc-steps 1000000000 --out e2
sed -e 's/name = "s"/name = "s2"/' -e 's/device = "cuda"/device = "cpu"/' -e 's/protocol = "quick"/protocol = "quick"\nseeds = [0, 0]/' cuda.toml > repeat.toml
row "study [eval] seeds = [0, 0]" '[ ! -e studies/s2/eval ]' -- study repeat.toml --only eval
"$bin" prepare --raw raw --out p6 --short-side 64 > /dev/null 2>&1
row "prepare --short-side 32 onto clips prepared at 64" 'grep -q " 0 reused" out.txt' -- prepare --raw raw --out p6 --short-side 32
cp -r data d2 && first_clip="$(python3 -c 'import json,sys; print(json.loads(open(sys.argv[1]).readline())["clip"])' d2/manifest.jsonl)"
mv "d2/$first_clip" outside.mp4 && ln -s "$scratch/outside.mp4" "d2/$first_clip"
row "a manifest clip that links outside the dataset" '' -- data inspect d2/manifest.jsonl
rm -rf imp2; "$bin" import dino enc/model.safetensors --out imp2 > race1.txt 2>&1 & race=$!
row "two imports racing for one new folder (the second)" '[ -f imp2/config.json ]' -- import dino enc/model.safetensors --out imp2
wait $race; echo "| (the first import) | $? | (last line) $(tail -1 race1.txt | cut -c1-150 | sed 's/|/\\|/g') | — |"
EGOSSL_FAULT=loader-panic row "a panic on a loader thread" '' -- bench loader data/manifest.jsonl --batch-size 2 --batches 2 --crop-size 32
row "bench loader --batch-size above the clip count" '' -- bench loader data/manifest.jsonl --batch-size 4096 --batches 2
row "segscore --voc on a folder that is not VOC2012" '' -- segscore enc --voc raw
