#!/usr/bin/env bash
# The panel's background queue: `bash queue.sh` adds one Policy Decorator and one DIPO seed at a
# time up to 5 (finished runs are skipped, so a stopped queue restarts where it was). CODE: a
# clean checkout of the commit to run (`python -m` runs the code of the directory it starts in).
set -uo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
ROOT=$(cd "$HERE/../.." && pwd)
CODE=${CODE:-$ROOT}
PY=${PY:-$ROOT/.venv/bin/python}
DP=${BENCH_DATA:-$HOME/.cache/bench}/base/adroit/Pen/diffusion/09dd92a92db2/best.pt
# the panel's pinned base, at the path its configs name (retraining it elsewhere gives other weights)
[ -f "$DP" ] || install -D "$HERE/bases/diffusion_best.pt" "$DP"
SHARED="--set sac.critic_layer_norm=True --set sac.actor_lr=3e-4 --set sac.critic_lr=3e-4 --set engine.threads=1"
cd "$CODE"
for n in 2 3 4 5; do
  $PY -m bench.cli run --methods policy_decorator,dipo --tasks adroit/Pen --base diffusion --seeds "$n" --steps 20000 \
    --base-ckpt adroit/Pen="$DP" $SHARED --set sac.learning_starts=500 --set engine.eval_every=5000 \
    --set policy_decorator:method.alpha=0.2 --set policy_decorator:method.H=10000 --out "$HERE" --jobs 1
done
