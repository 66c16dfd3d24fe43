#!/usr/bin/env bash
# The Door screen of the base-policy issue: Policy Decorator at the paper's alpha 0.3 and H 100k
# (`tab:hp`, its defaults for a Door BeT) on the pinned Door BeT (results/bases/door/), against the
# base alone, 2 seeds x 300k env steps, 50 fixed-seed evaluation episodes every 25k. The base acts
# in its checkpoint's mode (dropout on, the official code's). Each `bench run` skips finished runs
# and resumes killed ones, so a stopped queue restarts where it was:
#   bash results/door_screen/queue.sh            # both seeds, one after the other, one core each
#   bash results/door_screen/queue.sh 1-1        # one seed, beside another queue on the other core
# CODE: a clean checkout of the commit to run (`git worktree add --detach DIR main`); `python -m`
# runs the code of the directory it starts in, whatever PYTHONPATH says.
set -uo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
ROOT=$(cd "$HERE/../.." && pwd)
CODE=${CODE:-$ROOT}
PY=${PY:-$ROOT/.venv/bin/python}
BASE=$ROOT/results/bases/door/bet.pt
[ -f "$BASE" ] || { echo "queue.sh: the pinned Door BeT $BASE is not there (results/bases/README.md)" >&2; exit 2; }
SEEDS=${1:-2}
# Policy Decorator's settings of results/pen_comparison (the shared SAC settings chosen there)
SHARED="--set sac.learning_starts=2000 --set sac.critic_layer_norm=True --set sac.actor_lr=3e-4 --set sac.critic_lr=3e-4 --set engine.threads=1 --set engine.eval_every=25000"
cd "$CODE"
$PY -m bench.cli run --methods base,policy_decorator --tasks adroit/Door --base bet --seeds "$SEEDS" --steps 300000 \
  --base-ckpt adroit/Door="$BASE" $SHARED --out "$HERE" --jobs 1
