"""sb3_deco: decentralized counterfactual multi-agent actor-critic for networked agents, SB3-style.

Implements Q-Deco and V-Deco of "Decentralized Counterfactual Multi-Agent Actor-Critic Algorithms"
(Alg. 1 and 2) as per-agent Stable-Baselines3 learners, trained together by :class:`DecoTeam`.
"""

from sb3_deco.baselines import QCentral, QDecentral, QIndependent, VCentral, VDecentral, VIndependent
from sb3_deco.common.agent.base_algorithm import TrainingDivergedError
from sb3_deco.common.consensus.config import ConsensusConfig
from sb3_deco.common.consensus.manager import ConsensusManager
from sb3_deco.common.estimation.config import EstimatorConfig
from sb3_deco.common.team.callbacks import TeamCallback, TeamCheckpointCallback, TeamEvalCallback
from sb3_deco.common.team.config import TeamConfig
from sb3_deco.common.team.diagnostics import OwnDirectionCallback
from sb3_deco.common.team.distributed import DistributedDecoTeam, NullPolicy
from sb3_deco.common.team.team import DecoTeam
from sb3_deco.qdeco import QDeco, QDecoJointCritic
from sb3_deco.vdeco import VDeco
from sb3_deco.version import __version__

__all__ = [
    "ConsensusConfig",
    "ConsensusManager",
    "DecoTeam",
    "DistributedDecoTeam",
    "EstimatorConfig",
    "NullPolicy",
    "OwnDirectionCallback",
    "QCentral",
    "QDeco",
    "QDecentral",
    "QDecoJointCritic",
    "QIndependent",
    "TeamCallback",
    "TeamCheckpointCallback",
    "TeamConfig",
    "TeamEvalCallback",
    "TrainingDivergedError",
    "VCentral",
    "VDeco",
    "VDecentral",
    "VIndependent",
    "__version__",
]
