#!/usr/bin/env bash
# The Door study of the BeT-studies issue: Policy Decorator at the paper's alpha 0.3 and H 100k
# (`tab:hp`) on the pinned Door BeT (results/bases/door/), against the base alone, Residual RL and
# JSRL, 5 seeds x 300k env steps, 50 fixed-seed evaluation episodes every 25k; the settings of
# results/door_screen/ (its two seeds are this study's seeds 0 and 1 when the pinned base is the
# same). The base acts in its checkpoint's mode (dropout on, the official code's). Each `bench run`
# skips finished runs and resumes killed ones, so a stopped queue restarts where it was:
#   bash results/door_bet/queue.sh pd 2-2       # Policy Decorator and the base, seed 2 (one core)
#   bash results/door_bet/queue.sh rivals 0-0   # Residual RL and JSRL, seed 0, beside it on the other core
#   bash results/door_bet/queue.sh              # everything, one run at a time
# About 30 min per 300k run with a core to itself (results/door_screen/: 5.7 s per 1k env steps).
# CODE: a clean checkout of the commit to run (`git worktree add --detach DIR main`); `python -m`
# runs the code of the directory it starts in, whatever PYTHONPATH says.
set -uo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
ROOT=$(cd "$HERE/../.." && pwd)
CODE=${CODE:-$ROOT}
PY=${PY:-$ROOT/.venv/bin/python}
BASE=$ROOT/results/bases/door/bet.pt
[ -f "$BASE" ] || { echo "queue.sh: the pinned Door BeT $BASE is not there (results/bases/README.md)" >&2; exit 2; }
# Policy Decorator's settings of results/pen_comparison (the shared SAC settings chosen there), for every method
SHARED="--set sac.learning_starts=2000 --set sac.critic_layer_norm=True --set sac.actor_lr=3e-4 --set sac.critic_lr=3e-4 --set engine.threads=1 --set engine.eval_every=25000"
cd "$CODE"
run() {  # run METHODS SEEDS
  $PY -m bench.cli run --methods "$1" --tasks adroit/Door --base bet --seeds "$2" --steps 300000 \
    --base-ckpt adroit/Door="$BASE" $SHARED --out "$HERE" --jobs 1
}
case "${1:-}" in
  pd) run base,policy_decorator "${2:-0-4}" ;;
  rivals) run residual_rl,jsrl "${2:-0-4}" ;;
  "") run base,policy_decorator 0-4 && run residual_rl,jsrl 0-4 ;;
  *) echo "usage: queue.sh [pd|rivals [SEEDS]]" >&2; exit 2 ;;
esac
