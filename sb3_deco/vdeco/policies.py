from sb3_deco.common.agent.policies import DecoPolicy

#: V-Deco's policy: an actor on the agent's observation and a state-value head.
MlpPolicy = DecoPolicy
