"""The paper's comparison algorithms and an ablation, on the machinery of Q-Deco and V-Deco.

- ``QCentral`` / ``VCentral``: every agent gets the true team reward ``r̄``, one shared critic
  (``QCentralPerAgent``: one joint critic per agent, the ablation of sharing).
- ``QDecentral`` / ``VDecentral``: Zhang et al. (ICML 2018), consensus on the critic parameters.
- ``QIndependent`` / ``VIndependent``: each agent learns from its own reward alone, with no communication.
"""

from sb3_deco.baselines.central import QCentral, QCentralPerAgent, VCentral
from sb3_deco.baselines.decentral import QDecentral, VDecentral
from sb3_deco.baselines.independent import QIndependent, VIndependent

__all__ = ["QCentral", "QCentralPerAgent", "QDecentral", "QIndependent", "VCentral", "VDecentral", "VIndependent"]
