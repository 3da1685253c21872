#!/bin/bash
# tuning data: seed 0, classes 00 and 01, never reported. The choices of 2026-12-15 were
# made on generator version 1 (before commit 82be43e: no per-class look); this script now
# writes version 2 of the same objects and defects, under other lights.
set -e
HERE=$(cd "$(dirname "$0")" && pwd); VENV=${VENV:-$HERE/../.venv}
S=$VENV/bin/splatpose; export OMP_WAIT_POLICY=PASSIVE
mkdir -p "${1:-/tmp/tune}" && cd "${1:-/tmp/tune}"
$S synth data --classes 2 --size 128 --seed 0 > synth.log
for C in 00Brickling 01Studworm; do
  $S train data/$C --out models/$C > train-$C.log 2> train-$C.err
done
echo done > done.txt
