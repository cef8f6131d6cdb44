from sb3_deco.qdeco.policies import MlpPolicy
from sb3_deco.qdeco.qdeco import QDeco

__all__ = ["MlpPolicy", "QDeco"]
