"""``base``: the frozen base policy alone, evaluated with the same protocol (a reference line).

Nothing is collected or trained; the engine evaluates it once at step 0 and records that
result at every evaluation step of the run's grid (the policy never changes).
"""

from methods.method import EVAL_BASE, BasePolicyMethod, register_method


@register_method
class BaseOnly(BasePolicyMethod):
    name = "base"
    image_obs = True
    learns = False
    description = "the frozen base policy alone"

    def eval_act(self, obs, mode):
        return self.eval_step(obs, EVAL_BASE)[0]
