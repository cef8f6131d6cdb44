from sb3_deco.qdeco.policies import MlpPolicy
from sb3_deco.qdeco.qdeco import QDeco, QDecoJointCritic

__all__ = ["MlpPolicy", "QDeco", "QDecoJointCritic"]
