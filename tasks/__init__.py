"""Task registry, env factory, demonstrations.

Importing ``tasks`` registers every task with gymnasium as ``bench/<Name>-v0``, so
``gym.make("bench/Door-v0")`` gives a plain gymnasium env of it (``tasks.envs.TaskEnv``).
"""

import tasks.catalog  # noqa: F401  (fills the registry, and gymnasium's)
