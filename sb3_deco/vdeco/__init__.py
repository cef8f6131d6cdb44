from sb3_deco.vdeco.policies import MlpPolicy
from sb3_deco.vdeco.vdeco import VDeco

__all__ = ["MlpPolicy", "VDeco"]
