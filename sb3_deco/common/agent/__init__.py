"""The per-agent learner: its SB3 algorithm class, set-up, update, buffers, policies and critics."""
