"""Settings of the tiny training runs in the tests: the point is the bookkeeping, not the gait."""

ENVS, ROLLOUT, EPISODE = 4, 8, 20
ITERATION = ENVS * ROLLOUT  # env steps per PPO iteration

TINY = [
    "--device", "cpu", "--envs", str(ENVS), "--no-progress",
    "--set", "model.embed_dim=8", "--set", "model.ff_dim=32", "--set", "model.terrain_hidden=16",
    "--set", "model.head_hidden=16", "--set", f"ppo.num_steps={ROLLOUT}", "--set", f"env.max_episode_steps={EPISODE}",
    "--set", "run.eval_episodes=1", "--set", "env.terrain_count=1",
]
