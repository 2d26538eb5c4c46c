"""The search policy (§4): the Q-network and DQN trainer (`dqn`, `trainer`), the baselines of
§9.2 (`baselines`) and episodes of any policy with paired keys (`rollout`)."""
