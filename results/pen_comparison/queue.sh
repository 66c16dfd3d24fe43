#!/usr/bin/env bash
# The study's background queues, as the sessions run them, one core each: `bash queue.sh calql`
# (Cal-QL on the modified base: 2.5 h a seed with a core to itself, 2.2 h of it offline updates, so
# start it first in a session for a seed to finish in it), beside `bash queue.sh ft` (the
# fine-tuning methods on the modified base, FISH on the plain one) or `bash queue.sh plain`
# (Policy Decorator, Residual RL, JSRL on the plain base). Each `bench run` adds one seed per
# method and skips finished runs, so a stopped queue restarts where it was. `bash queue.sh calql 6-6`
# runs those Cal-QL seeds alone (a seed range needs CODE at 85871b6 or later), so that two Cal-QL
# queues can share the cores: `calql 6-6` beside `calql 7-7`.
# CODE: a clean checkout of the commit to run (`git worktree add --detach DIR main`); `python -m`
# runs the code of the directory it starts in, whatever PYTHONPATH says.
set -uo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
ROOT=$(cd "$HERE/../.." && pwd)
CODE=${CODE:-$ROOT}
PY=${PY:-$ROOT/.venv/bin/python}
DEMOS=${DEMOS:-$ROOT/../shared/data/adroit/pen_expert_25.npz}
CACHE=${BENCH_DATA:-$HOME/.cache/bench}/base/adroit/Pen/mlp  # where `bench train-base` keeps bases
PLAIN=$CACHE/b8f9e5030c83/checkpoints/step750.pt
MODIFIED=$CACHE/c5e2f7499b58/checkpoints/step250.pt
# the study's pinned bases, at the paths its configs name (retraining them elsewhere gives other weights)
[ -f "$PLAIN" ] || install -D "$HERE/bases/plain_mlp_step750.pt" "$PLAIN"
[ -f "$MODIFIED" ] || install -D "$HERE/bases/modified_mlp_step250.pt" "$MODIFIED"
SHARED="--set sac.learning_starts=2000 --set sac.critic_layer_norm=True --set sac.actor_lr=3e-4 --set sac.critic_lr=3e-4 --set engine.threads=1"
cd "$CODE"
plain() {  # plain METHODS SEEDS
  local pd=""  # Policy Decorator's own settings, only where it runs (bench refuses a method's --set without it)
  [[ $1 == *policy_decorator* ]] && pd="--set policy_decorator:method.alpha=0.3 --set policy_decorator:method.H=20000"
  $PY -m bench.cli run --methods "$1" --tasks adroit/Pen --base mlp --seeds "$2" --steps 100000 \
    --base-ckpt adroit/Pen="$PLAIN" --demos adroit/Pen="$DEMOS" $SHARED $pd --out "$HERE" --jobs 1
}
modified() {
  $PY -m bench.cli run --methods "$1" --tasks adroit/Pen --base mlp --variant modified --seeds "$2" --steps 100000 \
    --base-ckpt adroit/Pen="$MODIFIED" --demos adroit/Pen="$DEMOS" $SHARED --out "$HERE" --jobs 1
}
case "${1:-}" in
  plain) for n in $(seq 6 10); do plain policy_decorator "$n"; done
         for n in $(seq 5 10); do plain residual_rl,jsrl "$n"; done ;;
  calql) if [ -n "${2:-}" ]; then modified calql "$2"  # seeds A-B alone: two Cal-QL queues side by side
         else for n in $(seq 2 10); do modified calql "$n"; done; fi ;;
  ft) for n in $(seq 2 10); do modified sac_finetune,rlpd,rot "$n"; plain fish "$n"; done ;;
  *) echo "usage: queue.sh calql [SEEDS]|ft|plain" >&2; exit 2 ;;
esac
