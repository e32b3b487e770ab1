"""Learning on the inspection env: the PPO agent, the curriculum, evaluation of a checkpoint, and the
torch.distributed helpers that `agents/ppo_taichi.py` is built from (CleanRL keeps its evals beside its
scripts the same way)."""
