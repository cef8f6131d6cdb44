"""The joint env: ParallelEnv copies in process or in workers, batched envs, and the per-agent ``VecEnv`` views.

``sb3_deco.common.vec_env`` was one module before the move into folders; it is :mod:`sb3_deco.common.vec_env.joint`
now, and its names still resolve from here (``from sb3_deco.common.vec_env import JointVecEnv``).
"""

from sb3_deco.common import names_from

__getattr__ = names_from(__name__, "joint")
