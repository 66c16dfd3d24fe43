#!/usr/bin/env bash
# Pen on the paper's base (the BeT-studies issue, study 2): Policy Decorator at the paper's alpha 0.3
# and H 100k (`tab:hp`, Pen BeT) on the pinned Pen BeT (results/bases/pen/), against the base alone,
# Residual RL and JSRL, 5 seeds x 100k env steps, 50 fixed-seed evaluation episodes every 10k, beside
# the MLP comparison (results/pen_comparison/, whose shared SAC settings every method uses here).
# The base acts in its checkpoint's mode (dropout on, the official code's). Each `bench run` skips
# finished runs and resumes killed ones, so a stopped queue restarts where it was:
#   bash results/pen_bet/queue.sh pd 0-0       # Policy Decorator and the base, seed 0 (one core)
#   bash results/pen_bet/queue.sh rivals 0-0   # Residual RL and JSRL, seed 0, beside it on the other core
#   bash results/pen_bet/queue.sh              # everything, one run at a time
# CODE: a clean checkout of the commit to run (`git worktree add --detach DIR main`); `python -m`
# runs the code of the directory it starts in, whatever PYTHONPATH says.
set -uo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
ROOT=$(cd "$HERE/../.." && pwd)
CODE=${CODE:-$ROOT}
PY=${PY:-$ROOT/.venv/bin/python}
BASE=$ROOT/results/bases/pen/bet.pt
[ -f "$BASE" ] || { echo "queue.sh: the pinned Pen BeT $BASE is not there (results/bases/README.md)" >&2; exit 2; }
SHARED="--set sac.learning_starts=2000 --set sac.critic_layer_norm=True --set sac.actor_lr=3e-4 --set sac.critic_lr=3e-4 --set engine.threads=1 --set engine.eval_every=10000"
cd "$CODE"
run() {  # run METHODS SEEDS
  $PY -m bench.cli run --methods "$1" --tasks adroit/Pen --base bet --seeds "$2" --steps 100000 \
    --base-ckpt adroit/Pen="$BASE" $SHARED --out "$HERE" --jobs 1
}
case "${1:-}" in
  pd) run base,policy_decorator "${2:-0-4}" ;;
  rivals) run residual_rl,jsrl "${2:-0-4}" ;;
  "") run base,policy_decorator 0-4 && run residual_rl,jsrl 0-4 ;;
  *) echo "usage: queue.sh [pd|rivals [SEEDS]]" >&2; exit 2 ;;
esac
