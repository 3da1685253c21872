#!/bin/bash
# report data: the v2 generator (a look per class), seed 23 (SEED to change it), never used
# for a choice; NEWCOMER=0 leaves out the 64 px newcomer case
set -e
HERE=$(cd "$(dirname "$0")" && pwd); VENV=${VENV:-$HERE/../.venv}
S=$VENV/bin/splatpose; P=$VENV/bin/python; export OMP_WAIT_POLICY=PASSIVE
mkdir -p "${1:-/tmp/report}" && cd "${1:-/tmp/report}"
$S synth data --classes 5 --size 128 --seed ${SEED:-23} > synth.log
for C in $(ls data); do
  $S train data/$C --out models/$C > train-$C.log 2> train-$C.err
  $P "$HERE/issue12_eval_two_thresholds.py" models/$C data/$C > eval-$C.json 2> eval-$C.err
done
# the newcomer case of the issue: 64 px, 1100 iterations, seed 0
[ "${NEWCOMER:-1}" = 0 ] && { echo done > done.txt; exit 0; }
$S synth nc --classes 1 --size 64 > nc-synth.log
$S train nc/00Brickling --out nc-model --size 64 --iterations 1100 > nc-train.log 2> nc-train.err
$P "$HERE/issue12_eval_two_thresholds.py" nc-model nc/00Brickling > eval-nc.json 2> eval-nc.err
echo done > done.txt
