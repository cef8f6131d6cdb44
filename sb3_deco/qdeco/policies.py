from sb3_deco.common.agent.policies import DecoPolicy

#: Q-Deco's policy: an actor on the agent's observation and a Q head with one output per own action.
MlpPolicy = DecoPolicy
